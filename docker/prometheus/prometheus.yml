# Scrape configuration for a PACT serving host (docs/deploy.md, "Prometheus"): the monitor
# (every serving stage, and the backbone's and heads' counters it re-exports) and the gateway.
global:
  scrape_interval: 5s
rule_files: [alerts.yml]
scrape_configs:
  - job_name: pact-monitor
    static_configs: [{ targets: ["127.0.0.1:9464"] }]
  - job_name: pact-gateway
    authorization: { credentials_file: gateway-token }  # the PACT_GATEWAY_TOKEN value
    static_configs: [{ targets: ["127.0.0.1:8000"] }]
