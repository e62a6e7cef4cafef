apiVersion: apps/v1
kind: Deployment
metadata:
  name: dmin-serve
  labels:
    app.kubernetes.io/name: dmin-serve
    app.kubernetes.io/component: api
spec:
  # The HPA (hpa.yaml) owns the count from here on; two keep the PDB's one-at-a-time meaningful.
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: dmin-serve
      app.kubernetes.io/component: api
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod is ready within seconds (models load in the lifespan, /ready after warm-up),
      # so a rollout adds one before it removes one and never runs short.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dmin-serve
        app.kubernetes.io/component: api
    spec:
      # The service never calls the Kubernetes API.
      automountServiceAccountToken: false
      # preStop (5 s) + uvicorn's graceful shutdown (5 s, service/cli.py) + margin: a SIGTERM'd
      # pod finishes its in-flight requests and exits 0 before the kubelet would SIGKILL it.
      terminationGracePeriodSeconds: 15
      securityContext:
        # The image's user (Dockerfile: useradd --uid 10001 dmin).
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
              app.kubernetes.io/name: dmin-serve
              app.kubernetes.io/component: api
      containers:
        - name: dmin-serve
          image: dmin-serve:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["dmin", "serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: DMIN_HOST
              value: "0.0.0.0"
            - name: DMIN_PORT
              value: "8000"
            # One server process per pod: replicas are the unit of scale (each process is one
            # GIL's worth of work, and the HPA sizes by it).
            - name: DMIN_WORKERS
              value: "1"
            # The engine sizes its batch threads by os.cpu_count(), which in a container is the
            # node's core count; match the CPU limit instead.
            - name: DMIN_BATCH_THREADS
              value: "2"
            - name: DMIN_API_TOKEN
              valueFrom:
                secretKeyRef:
                  # Created by the operator (docs/deploy.md); no pod starts without it, so the
                  # service is never up without auth by accident.
                  name: dmin-api-token
                  key: token
            - name: PYTHONDONTWRITEBYTECODE
              value: "1"
          # Sized from docs/benchmarks.md (docs/deploy.md, "Resources"): one process is bound to
          # about one core by the GIL; the request covers the largest resident size measured
          # (a foreign rig under load) with headroom, the limit bounds a runaway.
          resources:
            requests:
              cpu: "1"
              memory: 320Mi
            limits:
              cpu: "2"
              memory: 512Mi
          # /health answers from the first moment; the models load before the port opens.
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 1
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          # 200 once the models are loaded and their warm-up inference has passed.
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # uvicorn closes its listening socket at SIGTERM; keep serving until the endpoint
              # removal has reached the Service's proxies, so no new connection is refused.
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # Python's tempfile and multiprocessing (DMIN_WORKERS > 1) write here.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
