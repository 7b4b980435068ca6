apiVersion: apps/v1
kind: Deployment
metadata:
  name: embedder
  labels: {app.kubernetes.io/name: embedder, app.kubernetes.io/part-of: vpr}
spec:
  replicas: 2
  selector: {matchLabels: {app.kubernetes.io/name: embedder}}
  template:
    metadata:
      labels: {app.kubernetes.io/name: embedder}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      containers:
        - name: embedder
          image: vpr:0.1.0
          command: ["python", "-m", "services.embedder"]
          ports:
            - {containerPort: 50051, name: grpc}
            - {containerPort: 9100, name: metrics}
            - {containerPort: 8086, name: health}
          env:
            - {name: VPR_CONFIG, value: /etc/vpr/vpr.toml}  # the vpr-config ConfigMap (config.yaml)
            - {name: VPR_EMBEDDER_HOST, value: "0.0.0.0"}
            - {name: VPR_EMBEDDER_PORT, value: "50051"}
            - {name: VPR_EMBEDDER_METRICS_PORT, value: "9100"}
            - {name: VPR_EMBEDDER_CACHE_REDIS_URL, value: "redis://redis:6379/3"}
            - {name: VPR_EMBEDDER_HEALTH_PORT, value: "8086"}
            - {name: VPR_EMBEDDER_THREADS, value: "2"}
            - {name: VPR_EMBEDDER_ONNX_CACHE_DIR, value: /data/gallery/.onnx-cache}
          volumeMounts: [{name: gallery, mountPath: /data/gallery}, {name: config, mountPath: /etc/vpr, readOnly: true}]
          # The probe batch against eager torch runs before SERVING; give it time.
          startupProbe: {grpc: {port: 8086}, periodSeconds: 5, failureThreshold: 60}
          readinessProbe: {grpc: {port: 8086}, periodSeconds: 5}
          livenessProbe: {grpc: {port: 8086}, periodSeconds: 10, failureThreshold: 3}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
      volumes:
        - name: gallery
          persistentVolumeClaim: {claimName: vpr-gallery}
        - name: config
          configMap: {name: vpr-config}
---
# Headless, so clients resolve every replica and balance round-robin themselves (gRPC keeps
# connections open, which a ClusterIP would pin to one pod).
apiVersion: v1
kind: Service
metadata:
  name: embedder
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: embedder}
  ports: [{name: grpc, port: 50051, targetPort: 50051}]
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: embedder
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: embedder}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource: {name: cpu, target: {type: Utilization, averageUtilization: 70}}
