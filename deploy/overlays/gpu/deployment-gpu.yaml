apiVersion: apps/v1
kind: Deployment
metadata:
  name: bevvlm
spec:
  strategy:
    rollingUpdate:
      # GPUs are scarce: replace pods one at a time without needing a spare GPU.
      maxSurge: 0
      maxUnavailable: 1
  template:
    spec:
      # Uncomment if the cluster's NVIDIA runtime is selected by RuntimeClass (GPU Operator
      # without it as the default runtime):
      # runtimeClassName: nvidia
      nodeSelector:
        # Label set by NVIDIA GPU Feature Discovery / the GPU Operator.
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: bevvlm
          startupProbe:
            grpc:
              port: 50051
              service: bevvlm.v1.Planner
            # CUDA context + weights upload + warm-up: up to 15 minutes.
            failureThreshold: 90
          resources:
            requests:
              cpu: "2"
              memory: 16Gi
              nvidia.com/gpu: "1"
            limits:
              cpu: "8"
              memory: 24Gi
              nvidia.com/gpu: "1"
