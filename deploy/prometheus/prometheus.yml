# Prometheus scraping one piezowatch monitor (docs/deploy.md, "Prometheus and Grafana").
# Check it with: promtool check config prometheus.yml
global:
  scrape_interval: 5s        # a window is 0.5 s of event time; 5 s keeps the trend, not each window
  evaluation_interval: 5s

rule_files:
  - piezowatch.rules.yml

scrape_configs:
  - job_name: piezowatch
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8321"]   # [http] listen of each monitor
    # With [http] tls_cert set:
    # scheme: https
    # tls_config:
    #   ca_file: /etc/prometheus/piezowatch-ca.pem

# The monitor's own alerts about itself (piezowatch.rules.yml) go to Alertmanager; the
# actuators' fault alerts come from the monitor's rule engine ([[alertmanager]] push).
alerting:
  alertmanagers:
    - static_configs:
        - targets: ["127.0.0.1:9093"]
