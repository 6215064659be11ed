# Alerting rules for bevvlm (Prometheus Operator PrometheusRule). For a plain Prometheus,
# take `.spec` as a rules file:  yq '.spec' deploy/prometheus/alerts.yaml > bevvlm-rules.yaml
# Thresholds are starting points; tune them for your model and hardware.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: bevvlm
spec:
  groups:
    - name: bevvlm.rules
      rules:
        - alert: BevvlmHighErrorRate
          # Planner calls (not health checks) failing with a server-side status (overload,
          # internal, unavailable, deadline), not client errors such as INVALID_ARGUMENT.
          # `method` is the gRPC path without the leading "/".
          expr: |
            sum by (namespace) (rate(bevvlm_requests_total{method=~"bevvlm[.]v1[.]Planner/.+", code=~"UNKNOWN|INTERNAL|UNAVAILABLE|DATA_LOSS|UNIMPLEMENTED|DEADLINE_EXCEEDED|RESOURCE_EXHAUSTED"}[5m]))
              /
            sum by (namespace) (rate(bevvlm_requests_total{method=~"bevvlm[.]v1[.]Planner/.+"}[5m]))
              > 0.05
          for: 10m
          labels:
            severity: warning
          annotations:
            summary: bevvlm error rate above 5%
            description: '{{ $value | humanizePercentage }} of bevvlm requests in {{ $labels.namespace }} failed with a server-side status over the last 5 minutes.'

        - alert: BevvlmQueueNearCapacity
          # 80% of BEVVLM_QUEUE_CAPACITY (64): keep in step with the ConfigMap.
          expr: max by (namespace, pod) (avg_over_time(bevvlm_queue_depth[5m])) > 51
          for: 5m
          labels:
            severity: warning
          annotations:
            summary: bevvlm queue above 80% of capacity
            description: 'Pod {{ $labels.pod }} in {{ $labels.namespace }} has had {{ $value | printf "%.0f" }} requests queued on average (capacity 64). The autoscaler may be at maxReplicas or pods may be slow to start.'

        - alert: BevvlmStalledUploads
          # Request bodies that did not arrive within BEVVLM_UPLOAD_TIMEOUT_MS: broken or very
          # slow client links, or a client holding streams open (such clients also show up as
          # bevvlm_rejected_total{reason="connection_uploads"} once they exceed
          # BEVVLM_MAX_UPLOADS_PER_CONNECTION).
          expr: sum by (namespace) (rate(bevvlm_upload_timeouts_total[5m])) > 0.1
          for: 10m
          labels:
            severity: warning
          annotations:
            summary: bevvlm clients are stalling uploads
            description: 'In {{ $labels.namespace }}, {{ $value | printf "%.2f" }} Plan/Render uploads per second timed out over the last 5 minutes.'

        - alert: BevvlmQueueFullRejections
          expr: sum by (namespace) (rate(bevvlm_rejected_total{reason="queue_full"}[5m])) > 0
          for: 5m
          labels:
            severity: critical
          annotations:
            summary: bevvlm is rejecting requests with RESOURCE_EXHAUSTED
            description: 'bevvlm in {{ $labels.namespace }} rejects {{ $value | printf "%.2f" }} requests/s because its queue is full.'

        - alert: BevvlmHighP99Latency
          expr: |
            histogram_quantile(0.99,
              sum by (namespace, le) (rate(bevvlm_request_duration_seconds_bucket{method="bevvlm.v1.Planner/Plan"}[5m]))
            ) > 5
          for: 10m
          labels:
            severity: warning
          annotations:
            summary: bevvlm Plan p99 latency above 5 s
            description: 'p99 Plan latency in {{ $labels.namespace }} is {{ $value | humanizeDuration }}.'

        - alert: BevvlmHighFallbackRate
          # Share of planner calls whose model output was replaced by a baseline.
          expr: |
            sum by (namespace) (rate(bevvlm_fallback_total[10m]))
              /
            sum by (namespace) (rate(bevvlm_stage_duration_seconds_count{stage="plan"}[10m]))
              > 0.1
          for: 15m
          labels:
            severity: warning
          annotations:
            summary: bevvlm falls back to a baseline planner for more than 10% of requests
            description: '{{ $value | humanizePercentage }} of plans in {{ $labels.namespace }} used a fallback.'

        - alert: BevvlmNotReady
          # Longer than the startup probe's 10-minute allowance for model load.
          expr: max by (namespace, pod) (bevvlm_ready) == 0
          for: 15m
          labels:
            severity: warning
          annotations:
            summary: bevvlm pod not ready
            description: 'Pod {{ $labels.pod }} in {{ $labels.namespace }} has reported bevvlm_ready=0 for 15 minutes (model not loaded / warming up / draining).'

        - alert: BevvlmTargetDown
          expr: up{job="bevvlm"} == 0
          for: 5m
          labels:
            severity: warning
          annotations:
            summary: bevvlm metrics endpoint unreachable
            description: 'Prometheus cannot scrape {{ $labels.instance }} ({{ $labels.pod }}) in {{ $labels.namespace }}.'
