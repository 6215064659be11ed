# Scales on the server's own queue, not on CPU/GPU utilisation. Needs the Pods metric
# `bevvlm_queue_depth` in the custom metrics API (deploy/prometheus/adapter-rules.yaml).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: bevvlm
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: bevvlm
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: bevvlm_queue_depth
        target:
          type: AverageValue
          # Half a batch (BEVVLM_MAX_BATCH_SIZE=8) waiting per pod on average; the queue holds
          # BEVVLM_QUEUE_CAPACITY=64 before it answers RESOURCE_EXHAUSTED.
          averageValue: "4"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # New pods pay a model load; do not give them back on a short lull.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
