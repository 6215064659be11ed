# Prometheus Operator scrape config (CRD monitoring.coreos.com/v1). Remove it from
# kustomization.yaml if the cluster has no Prometheus Operator (pods also carry
# prometheus.io/* annotations). Your Prometheus' serviceMonitorSelector may require a label
# such as `release: kube-prometheus-stack`; add it in an overlay.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: bevvlm
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: bevvlm
      bevvlm.io/metrics: "true"
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
