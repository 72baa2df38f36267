# Recording and alerting rules for piezowatch (docs/metrics.md lists the metrics).
# Check: promtool check rules piezowatch.rules.yml; promtool test rules piezowatch.rules.test.yml
#
# The actuators' faults (broken wire, breakdown, overheating, ...) are alerted by the monitor's
# own rule engine on event time and pushed to Alertmanager with fingerprints Alertmanager
# shares; these rules watch the monitor and its data, and add what only a fleet-wide view sees.
groups:
  - name: piezowatch.recording
    rules:
      - record: piezowatch:frames:rate1m
        expr: sum by (site, actuator) (rate(piezowatch_frames_total[1m]))
      - record: piezowatch:bad_frames:ratio_rate5m
        expr: |
          sum by (site, actuator) (rate(piezowatch_bad_frames_total[5m]))
          / (sum by (site, actuator) (rate(piezowatch_bad_frames_total[5m]))
             + sum by (site, actuator) (rate(piezowatch_frames_total[5m])))
      - record: piezowatch:impacts:rate5m
        expr: sum by (site, actuator) (rate(piezowatch_actuator_impacts_total[5m]))
      - record: piezowatch:temperature_margin_celsius
        expr: piezowatch_actuator_max_temperature_celsius - piezowatch_actuator_temperature_celsius
      - record: piezowatch:alerts_firing:sum
        expr: sum by (rule) (piezowatch_alerts{state="firing"})
      - record: piezowatch:delivery_latency_seconds:p95_5m
        expr: histogram_quantile(0.95, sum by (endpoint, le) (rate(piezowatch_delivery_latency_seconds_bucket[5m])))

  - name: piezowatch.alerts
    rules:
      - alert: PiezowatchDown
        expr: up{job="piezowatch"} == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "piezowatch monitor {{ $labels.instance }} is not answering scrapes"
      - alert: PiezowatchActuatorSilent
        expr: piezowatch:frames:rate1m == 0
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.site }}/{{ $labels.actuator }}: no IV frames for 2 minutes"
      - alert: PiezowatchBadFrames
        expr: piezowatch:bad_frames:ratio_rate5m > 0.01
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.site }}/{{ $labels.actuator }}: {{ $value | humanizePercentage }} of its frames rejected"
      - alert: PiezowatchNearTemperatureLimit
        expr: piezowatch:temperature_margin_celsius < 5
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.site }}/{{ $labels.actuator }}: {{ $value | printf \"%.1f\" }} °C below its max_temp_c"
      - alert: PiezowatchDeliveriesStuck
        expr: sum by (instance, endpoint) (piezowatch_outbox_notifications{status="pending"}) > 0
          and on (instance, endpoint) sum by (instance, endpoint) (increase(piezowatch_delivery_failures_total[10m])) > 0
        for: 10m
        labels: {severity: critical}
        annotations:
          summary: "alert deliveries to {{ $labels.endpoint }} failing for 10 minutes"
      - alert: PiezowatchReceiveBacklog
        expr: piezowatch_receive_queue_messages > 1000
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.instance }}: {{ $value }} messages queued, the monitor falls behind"
