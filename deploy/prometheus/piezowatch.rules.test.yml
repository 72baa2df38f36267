# promtool test rules piezowatch.rules.test.yml: the rules on synthetic series.
rule_files:
  - piezowatch.rules.yml
evaluation_interval: 15s
tests:
  - interval: 15s
    input_series:
      - series: 'piezowatch_frames_total{job="piezowatch",instance="m:8321",site="p",actuator="a1"}'
        values: '0+150x10 1500x20'          # 10 frames/s, then none
      - series: 'piezowatch_bad_frames_total{job="piezowatch",instance="m:8321",site="p",actuator="a1",reason="length"}'
        values: '0+3x30'                    # 0.2 bad frames/s against 10 accepted: 2 %
      - series: 'piezowatch_actuator_temperature_celsius{job="piezowatch",instance="m:8321",site="p",actuator="a1"}'
        values: '70+0.5x15 77.5x15'         # flat from 3.75 min: the alert's value is the same
                                            # whichever rule group promtool evaluates first
      - series: 'piezowatch_actuator_max_temperature_celsius{job="piezowatch",instance="m:8321",site="p",actuator="a1"}'
        values: '80x30'
      - series: 'up{job="piezowatch",instance="m:8321"}'
        values: '1x10 0x20'
    promql_expr_test:
      - expr: piezowatch:temperature_margin_celsius
        eval_time: 1m
        exp_samples:
          - labels: 'piezowatch:temperature_margin_celsius{site="p",actuator="a1",job="piezowatch",instance="m:8321"}'
            value: 8
      - expr: piezowatch:frames:rate1m
        eval_time: 2m
        exp_samples:
          - labels: 'piezowatch:frames:rate1m{site="p",actuator="a1"}'
            value: 10
    alert_rule_test:
      - alertname: PiezowatchNearTemperatureLimit
        eval_time: 2m
        exp_alerts: []                       # margin 6 °C at 2 min
      - alertname: PiezowatchNearTemperatureLimit
        eval_time: 4m
        exp_alerts:
          - exp_labels: {severity: warning, site: p, actuator: a1, job: piezowatch, instance: "m:8321"}
            exp_annotations:
              summary: "p/a1: 2.5 °C below its max_temp_c"
      - alertname: PiezowatchDown
        eval_time: 4m
        exp_alerts:
          - exp_labels: {severity: critical, job: piezowatch, instance: "m:8321"}
            exp_annotations:
              summary: "piezowatch monitor m:8321 is not answering scrapes"
      - alertname: PiezowatchActuatorSilent
        eval_time: 6m
        exp_alerts:
          - exp_labels: {severity: warning, site: p, actuator: a1}
            exp_annotations:
              summary: "p/a1: no IV frames for 2 minutes"
      - alertname: PiezowatchBadFrames
        eval_time: 2m
        exp_alerts: []                       # not yet for 5 minutes
