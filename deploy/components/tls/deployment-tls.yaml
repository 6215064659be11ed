apiVersion: apps/v1
kind: Deployment
metadata:
  name: bevvlm
spec:
  template:
    spec:
      containers:
        - name: bevvlm
          startupProbe:
            grpc: null
            tcpSocket:
              port: grpc
          readinessProbe:
            grpc: null
            tcpSocket:
              port: grpc
          livenessProbe:
            grpc: null
            tcpSocket:
              port: grpc
          volumeMounts:
            - name: tls
              mountPath: /etc/bevvlm/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: bevvlm-tls
            defaultMode: 0440
