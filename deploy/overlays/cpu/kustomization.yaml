# CPU deployment: kubectl apply -k deploy/overlays/cpu
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bevvlm

resources:
  - ../../base

images:
  - name: bevvlm
    newName: registry.example.com/bevvlm
    newTag: 0.1.0

configMapGenerator:
  - name: bevvlm-config
    behavior: merge
    literals:
      - BEVVLM_DEVICE=cpu
