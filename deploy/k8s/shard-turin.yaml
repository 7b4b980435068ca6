# One Deployment per city; replicas of a city are interchangeable (the router round-robins them).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: shard-turin
  labels: {app.kubernetes.io/name: shard, vpr/city: turin, app.kubernetes.io/part-of: vpr}
spec:
  replicas: 2
  selector: {matchLabels: {app.kubernetes.io/name: shard, vpr/city: turin}}
  template:
    metadata:
      labels: {app.kubernetes.io/name: shard, vpr/city: turin}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      containers:
        - name: shard
          image: vpr:0.1.0
          command: ["python", "-m", "services.shard"]
          ports:
            - {containerPort: 50052, name: grpc}
            - {containerPort: 9100, name: metrics}
            - {containerPort: 8086, name: health}
          env:
            - {name: VPR_CONFIG, value: /etc/vpr/vpr.toml}  # the vpr-config ConfigMap (config.yaml)
            - {name: VPR_SHARD_HOST, value: "0.0.0.0"}
            - {name: VPR_SHARD_PORT, value: "50052"}
            - {name: VPR_SHARD_METRICS_PORT, value: "9100"}
            - {name: VPR_SHARD_HEALTH_PORT, value: "8086"}
            - {name: VPR_SHARD_STORE_ROOT, value: /data/gallery}
            - {name: VPR_SHARD_CITY, value: turin}
            - {name: VPR_SHARD_EAGER_LOAD, value: "true"}
            - {name: VPR_SHARD_REGISTRY_REDIS_URL, value: "redis://redis:6379/0"}
            - name: POD_IP
              valueFrom: {fieldRef: {fieldPath: status.podIP}}
            - {name: VPR_SHARD_ADVERTISE_ADDRESS, value: "$(POD_IP):50052"}
          volumeMounts: [{name: gallery, mountPath: /data/gallery, readOnly: true}, {name: config, mountPath: /etc/vpr, readOnly: true}]
          # Loading a large city's index takes a while: the startup probe covers it.
          startupProbe: {grpc: {port: 8086}, periodSeconds: 5, failureThreshold: 120}
          readinessProbe: {grpc: {port: 8086}, periodSeconds: 5}
          livenessProbe: {grpc: {port: 8086}, periodSeconds: 10, failureThreshold: 3}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 8Gi}
      volumes:
        - name: gallery
          persistentVolumeClaim: {claimName: vpr-gallery}
        - name: config
          configMap: {name: vpr-config}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: shard-turin
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: shard-turin}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource: {name: cpu, target: {type: Utilization, averageUtilization: 70}}
