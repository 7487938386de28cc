# GMFlow refiner on Kubernetes: `kubectl apply -k deploy/k8s` (Deployment, headless Service,
# HorizontalPodAutoscaler, PodDisruptionBudget).  The image is the repository's Dockerfile:
#   docker build -t gmflow-refiner:0.1.0 . && (push it to your registry and set `image:` below)
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gmflow-refiner
  labels: { app.kubernetes.io/name: gmflow-refiner, app.kubernetes.io/component: inference }
spec:
  replicas: 2  # the HPA takes over from here
  selector:
    matchLabels: { app.kubernetes.io/name: gmflow-refiner }
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 0, maxSurge: 1 }  # capacity never drops during a rollout
  template:
    metadata:
      labels: { app.kubernetes.io/name: gmflow-refiner, app.kubernetes.io/component: inference }
      annotations:  # for Prometheus' kubernetes_sd pod discovery with the usual relabelling
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # > GMFLOW_GRACE_S: SIGTERM sets health NOT_SERVING (readiness drops the pod from the
      # Service) and in-flight calls get GMFLOW_GRACE_S to finish before the kill.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: refiner
          image: gmflow-refiner:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - { name: grpc, containerPort: 50051, protocol: TCP }
            - { name: metrics, containerPort: 9090, protocol: TCP }
            - { name: health, containerPort: 50052, protocol: TCP }
          env:
            - { name: GMFLOW_WORKERS, value: "2" }
            - { name: GMFLOW_QUEUE_SIZE, value: "8" }
            - { name: GMFLOW_ORT_THREADS, value: "1" }
            - { name: GMFLOW_GRACE_S, value: "10" }
            - { name: GMFLOW_LOG_JSON, value: "true" }
            # Your own objects / model: mount them (volumes below) and point these at them.
            # - { name: GMFLOW_OBJECTS, value: /data/objects }
            # - { name: GMFLOW_MODEL, value: /data/model }
          # Sizing per replica (2 workers x 1 ORT thread), until a load-test run refines it:
          #   memory: 362 MiB resident after warm-up and 20 RefinePose calls on the demo objects
          #     (VmRSS of `gmflow serve --workers 2` with gmflow-small, measured on the 2-core dev
          #     machine); the 600 Mi request leaves room for the mesh cache of larger objects
          #     (GMFLOW_MESH_CACHE_MB), the 1 Gi limit catches a leak.
          #   cpu: a saturated replica uses up to 2 cores (one per worker); 1 core is the steady
          #     load per replica, and the HPA scales out at 70 % of it.
          resources:
            requests: { cpu: "1", memory: 600Mi }
            limits: { memory: 1Gi }  # no CPU limit: CFS throttling would inflate tail latency
          # Native gRPC probes (grpc.health.v1): NOT_SERVING until the model is loaded and
          # warmed up, and again while draining.  They ask the health port (GMFLOW_HEALTH_PORT,
          # its own threads and RPC limit): on 50051 a flood past the concurrent-RPC backstop
          # refuses health checks too, and a busy pod would fail liveness and be restarted.
          startupProbe:
            grpc: { port: 50052, service: gmflow.v1.PoseRefiner }
            periodSeconds: 2
            # model load + warm-up, which builds the contour templates of up to 64 objects when the
            # pod's template cache is empty (1.5-3 s each on two cores): up to 5 minutes
            failureThreshold: 150
          readinessProbe:
            grpc: { port: 50052, service: gmflow.v1.PoseRefiner }
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc: { port: 50052 }  # the whole server ("" service)
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: tmp, mountPath: /tmp }
            # GMFLOW_TEMPLATE_CACHE (the image's default): ~1.5 MiB of contour templates per object
            - { name: template-cache, mountPath: /var/cache/gmflow/templates }
            # - { name: user-data, mountPath: /data, readOnly: true }
      volumes:
        - name: tmp
          emptyDir: { sizeLimit: 64Mi }
        - name: template-cache  # per pod; a shared volume (ReadWriteMany) saves each new pod the builds
          emptyDir: { sizeLimit: 512Mi }
        # - name: user-data
        #   persistentVolumeClaim: { claimName: gmflow-data }
