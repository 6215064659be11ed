apiVersion: apps/v1
kind: Deployment
metadata:
  name: bevvlm
  labels:
    app.kubernetes.io/name: bevvlm
    app.kubernetes.io/component: server
spec:
  # No `replicas`: the HorizontalPodAutoscaler owns the count (hpa.yaml).
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: bevvlm
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Bring the new pod up (model load + warm-up) before taking an old one away.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bevvlm
        app.kubernetes.io/component: server
      annotations:
        # For annotation-based scrapers; with the Prometheus Operator use servicemonitor.yaml.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      enableServiceLinks: false
      # preStop sleep (5 s) + BEVVLM_DRAIN_TIMEOUT_S (20 s) + margin.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: bevvlm
              app.kubernetes.io/component: server
      containers:
        - name: bevvlm
          image: bevvlm
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: bevvlm-config
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # Native gRPC probes (grpc.health.v1.Health, Kubernetes >= 1.27). The server reports
          # NOT_SERVING until the model is loaded and warmed up, and again while draining.
          startupProbe:
            grpc:
              port: 50051
              service: bevvlm.v1.Planner
            periodSeconds: 10
            timeoutSeconds: 5
            # Up to 10 minutes for model load + warm-up before the kubelet gives up.
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: bevvlm.v1.Planner
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 2
            successThreshold: 1
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            # Generous: a busy CPU pod must not be killed for a slow answer, and
            # failureThreshold x periodSeconds stays above the drain timeout.
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              # Let endpoint removal reach clients and proxies before SIGTERM starts the drain.
              # debian:bookworm-slim has /bin/sleep. On Kubernetes >= 1.30 the built-in action
              # `sleep: {seconds: 5}` does the same without a binary in the image.
              exec:
                command: ["/bin/sleep", "5"]
          resources:
            # Size for your model: the defaults suit a small Qwen2.5-VL on CPU.
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        # Placeholder for your own model (set BEVVLM_MODEL=/models/<dir>): replace the
        # emptyDir with a PVC, e.g.
        #   persistentVolumeClaim:
        #     claimName: bevvlm-models
        #     readOnly: true
        # or an image volume / init container that copies the model in (deploy/README.md).
        - name: models
          emptyDir:
            sizeLimit: 1Mi
