# Optional: serve gRPC over TLS (optionally mTLS) from the Secret `bevvlm-tls`
# (type kubernetes.io/tls: tls.crt, tls.key and, for client certificates, ca.crt — the layout
# cert-manager writes). Enable in an overlay:
#   components:
#     - ../../components/tls
#
# CAVEAT: the kubelet's native gRPC probes speak plaintext only, so with TLS on they cannot
# reach grpc.health.v1.Health. This component falls back to TCP probes on the gRPC port,
# which only prove the port is open (not that the model is loaded). See deploy/README.md.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component

configMapGenerator:
  - name: bevvlm-config
    behavior: merge
    literals:
      - BEVVLM_TLS_CERT=/etc/bevvlm/tls/tls.crt
      - BEVVLM_TLS_KEY=/etc/bevvlm/tls/tls.key
      # mTLS: require client certificates signed by this CA. Comment out for server-only TLS.
      - BEVVLM_TLS_CLIENT_CA=/etc/bevvlm/tls/ca.crt

patches:
  - path: deployment-tls.yaml
