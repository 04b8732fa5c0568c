# a4a-server replicas. The drain: on deletion the pod leaves the Service's endpoints while
# preStop sleeps (clients and proxies stop picking it), then SIGTERM starts the server's drain
# of --drain-timeout-secs, and the server exits at most one second after it. The grace period
# covers all three: 5 + 20 + 1 <= 30.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: a4a
  labels:
    app.kubernetes.io/name: a4a
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: a4a
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: a4a
      annotations:
        # For a Prometheus that discovers pods by annotation; with the Prometheus operator use
        # a PodMonitor on the port named metrics instead.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9187"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: a4a
          image: localhost/a4a-server:cpu
          args: [serve, --config, /etc/a4a/models.toml]
          env:
            - name: A4A_ADDR
              value: 0.0.0.0:50051
            - name: A4A_METRICS_ADDR
              value: 0.0.0.0:9187
            - name: A4A_DRAIN_TIMEOUT_SECS
              value: "20"
            # Candle's CPU threads: one per core of the limit below.
            - name: RAYON_NUM_THREADS
              value: "4"
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9187
              protocol: TCP
          # Size memory to the checkpoints: weights stay resident once, in the compute dtype
          # (pi0's ~3.3 B parameters are ~13 GB in F32, half in BF16; docs/model-formats.md).
          # Equal requests and limits give the pod the Guaranteed class.
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
            limits:
              cpu: "4"
              memory: 16Gi
          # Loading and the warm-up forward of a large checkpoint take a while: the startup
          # probe allows 10 minutes before liveness applies.
          startupProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            preStop:
              exec:
                command: [sleep, "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: config
              mountPath: /etc/a4a
              readOnly: true
            - name: models
              mountPath: /models
              readOnly: true
            # The embedded models (a server started without --config) are written here.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: a4a-models
        - name: models
          persistentVolumeClaim:
            claimName: a4a-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
