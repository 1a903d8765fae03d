# Scrapes the fleet console's metrics (`exo-cloud serve --http 127.0.0.1:8470`, or the
# `console` section of the cloud config). The console serves loopback only: run Prometheus on
# the cloud host, or reach the port through an SSH tunnel.
global:
  scrape_interval: 15s
scrape_configs:
  - job_name: exo-cloud
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8470"]
        labels:
          shard: a
