# Ingress: gRPC (50051) from pods labelled bevvlm.io/client=true in this namespace or from
# namespaces labelled bevvlm.io/client=true; metrics (9090) from the `monitoring` namespace.
# Kubelet probes come from the node and are allowed by most CNIs regardless of this policy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: bevvlm
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: bevvlm
      app.kubernetes.io/component: server
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              bevvlm.io/client: "true"
        - namespaceSelector:
            matchLabels:
              bevvlm.io/client: "true"
      ports:
        - port: 50051
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9090
          protocol: TCP
