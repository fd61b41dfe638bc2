# Prometheus alerting rules for extods (docs/monitoring.md): load with rule_files: [prometheus-alerts.yml]
groups:
  - name: extods
    rules:
      - alert: ExtodsAreaMissing
        # an area that gave no on-time update in two periods in a row (dropped out, or too slow for the threshold)
        expr: extods_area_missing_periods >= 2
        labels:
          severity: warning
        annotations:
          summary: "extods area {{ $labels.area }} missing for {{ $value }} periods"
          description: "No on-time update from area {{ $labels.area }} in the last {{ $value }} periods of {{ $labels.instance }}: its period setpoints were solved without it (see the status page, the agent's log and its link)."
      - alert: ExtodsCoordinatorDown
        expr: up{job="extods-coordinator"} == 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "extods coordinator {{ $labels.instance }} not scraped for 5 minutes"
