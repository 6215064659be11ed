# Headless Service: DNS returns every ready pod IP, so gRPC clients can balance per request
# (`dns:///bevvlm-headless.<namespace>.svc.cluster.local:50051` with the round_robin policy).
apiVersion: v1
kind: Service
metadata:
  name: bevvlm-headless
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
---
# ClusterIP Service: one virtual IP. kube-proxy balances CONNECTIONS, not requests, so a
# long-lived gRPC channel sticks to one pod; use it for simple clients, L7 proxies / meshes,
# and for metrics scraping (the ServiceMonitor selects this Service only).
apiVersion: v1
kind: Service
metadata:
  name: bevvlm
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
    bevvlm.io/metrics: "true"
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
