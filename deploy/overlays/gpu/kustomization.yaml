# GPU deployment (one NVIDIA GPU per pod): kubectl apply -k deploy/overlays/gpu
# Needs the NVIDIA device plugin (or GPU Operator) on the GPU nodes.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bevvlm

resources:
  - ../../base

images:
  - name: bevvlm
    newName: registry.example.com/bevvlm
    newTag: 0.1.0-cuda

configMapGenerator:
  - name: bevvlm-config
    behavior: merge
    literals:
      - BEVVLM_DEVICE=cuda
      # Batch size and queue capacity stay at the base values (8 / 64): tune them for your GPU
      # and model, and keep hpa-gpu.yaml's target and deploy/prometheus/alerts.yaml's queue
      # threshold in step with them.

patches:
  - path: deployment-gpu.yaml
  - path: hpa-gpu.yaml
