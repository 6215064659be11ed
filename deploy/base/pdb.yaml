apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: bevvlm
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
spec:
  maxUnavailable: 1
  # Pods still loading the model may be evicted without waiting for them to become ready.
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: bevvlm
      app.kubernetes.io/component: server
