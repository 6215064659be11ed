# One GPU per pod: fewer, bigger replicas. The Pods metric target stays the base one.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: bevvlm
spec:
  minReplicas: 1
  maxReplicas: 4
