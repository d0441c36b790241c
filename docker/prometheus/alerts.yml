# Alerting rules for PACT serving (docs/server.md, "Metrics"); the scrape jobs are prometheus.yml's.
# The budget is 1/13 s = 0.0769 s (the monitor's --rate-hz 13); change it here with the rate.
# tests/test_server_integration.py runs `promtool check rules` on this file.
groups:
  - name: pact-serving
    rules:
      - alert: PactDeadlineMissesRising
        expr: >
          sum by (robot) (rate(pact_deadline_misses_total[5m]))
            / sum by (robot) (rate(pact_scans_total[5m])) > 0.01
        for: 2m
        labels: { severity: warning }
        annotations:
          summary: "robot {{ $labels.robot }}: {{ $value | humanizePercentage }} of its actions miss the 76.9 ms deadline"
      - alert: PactP99OverBudget
        expr: >
          histogram_quantile(0.99, sum by (le) (rate(pact_stage_latency_seconds_bucket{stage="e2e_policy"}[5m])))
            > 0.0769
        for: 5m
        labels: { severity: critical }
        annotations:
          summary: "scan-to-action p99 is {{ $value | humanizeDuration }}, over the 76.9 ms budget"
      - alert: PactRoleDown
        expr: pact_live_instances == 0
        for: 1m
        labels: { severity: critical }
        annotations:
          summary: "no live {{ $labels.role }} process (its liveliness token is gone)"
      - alert: PactInputQueueFull
        expr: sum by (role, process) (rate(pact_dropped_messages_total{reason="queue_full"}[5m])) > 0
        for: 2m
        labels: { severity: warning }
        annotations:
          summary: "{{ $labels.role }} {{ $labels.process }} drops messages: its input queue is full (overloaded)"
      - alert: PactRejectingMessages
        expr: sum by (role, code) (rate(pact_rejected_messages_total[5m])) > 1
        for: 5m
        labels: { severity: warning }
        annotations:
          summary: "{{ $labels.role }} rejects {{ $value | humanize }} messages/s ({{ $labels.code }})"
      - alert: PactBundleMismatch
        expr: count(count by (bundle) (pact_build_info{bundle!=""})) > 1
        for: 5m
        labels: { severity: critical }
        annotations:
          summary: "the backbone and heads serve {{ $value }} different bundles"
      - alert: PactTrunkMismatch
        expr: sum by (role, process) (increase(pact_rejected_messages_total{code="trunk_mismatch"}[5m])) > 0
        labels: { severity: critical }
        annotations:
          summary: "{{ $labels.role }} {{ $labels.process }} receives embeddings of another trunk than its heads read (not computed)"
      - alert: PactScrapeDown
        expr: up{job=~"pact-.*"} == 0
        for: 1m
        labels: { severity: critical }
        annotations:
          summary: "Prometheus cannot scrape {{ $labels.job }} ({{ $labels.instance }})"
