# Alerting rules for the Prometheus Operator:
#   kubectl apply -n bevvlm -k deploy/prometheus
# Your Prometheus' ruleSelector may need a label (e.g. `release: kube-prometheus-stack`).
# adapter-rules.yaml is NOT a Kubernetes object: it is Helm values for prometheus-adapter.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/name: bevvlm
      app.kubernetes.io/part-of: bevvlm

resources:
  - alerts.yaml
