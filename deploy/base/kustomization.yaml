# bevvlm base: namespace-agnostic. Deploy an overlay (deploy/overlays/cpu or gpu), not this.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/part-of: bevvlm
      app.kubernetes.io/managed-by: kustomize
    includeSelectors: false
    includeTemplates: true

resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml
  - servicemonitor.yaml
  - networkpolicy.yaml

# Server settings as environment variables (12-factor). The generated name carries a content
# hash, so changing a setting rolls the Deployment. Overlays merge their own values.
configMapGenerator:
  - name: bevvlm-config
    envs:
      - config.env

# The container image is `bevvlm`; each overlay sets the registry and tag (`images:`).
