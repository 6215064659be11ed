# Prometheus Adapter rule exposing the gauge `bevvlm_queue_depth` as a Pods custom metric,
# which deploy/base/hpa.yaml targets (average value per pod).
#
# As Helm values for the prometheus-community/prometheus-adapter chart:
#   helm upgrade --install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/prometheus/adapter-rules.yaml \
#     --set prometheus.url=http://prometheus-operated.monitoring.svc --set prometheus.port=9090
# Without Helm, the list under `rules.custom` is the `rules:` list of the adapter's config.yaml.
#
# Check:  kubectl get --raw \
#   "/apis/custom.metrics.k8s.io/v1beta1/namespaces/bevvlm/pods/*/bevvlm_queue_depth"
rules:
  default: false
  custom:
    - seriesQuery: 'bevvlm_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: "namespace"}
          pod: {resource: "pod"}
      name:
        matches: "^bevvlm_queue_depth$"
        as: "bevvlm_queue_depth"
      # Averaged over 1 m so one scrape of a burst does not trigger a scale-up; `max by` keeps
      # one series per pod even if a pod is scraped through more than one target.
      metricsQuery: 'max by (<<.GroupBy>>) (avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))'
