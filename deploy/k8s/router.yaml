apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  labels: {app.kubernetes.io/name: router, app.kubernetes.io/part-of: vpr}
spec:
  replicas: 2
  selector: {matchLabels: {app.kubernetes.io/name: router}}
  template:
    metadata:
      labels: {app.kubernetes.io/name: router}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9100"}
    spec:
      containers:
        - name: router
          image: vpr:0.1.0
          command: ["python", "-m", "services.router"]
          ports:
            - {containerPort: 50053, name: grpc}
            - {containerPort: 9100, name: metrics}
            - {containerPort: 8086, name: health}
          env:
            - {name: VPR_CONFIG, value: /etc/vpr/vpr.toml}  # the vpr-config ConfigMap (config.yaml)
            - {name: VPR_ROUTER_HOST, value: "0.0.0.0"}
            - {name: VPR_ROUTER_PORT, value: "50053"}
            - {name: VPR_ROUTER_METRICS_PORT, value: "9100"}
            - {name: VPR_ROUTER_HEALTH_PORT, value: "8086"}
            - {name: VPR_ROUTER_REGISTRY_REDIS_URL, value: "redis://redis:6379/0"}
            - {name: VPR_ROUTER_CACHE_REDIS_URL, value: "redis://redis:6379/1"}
          volumeMounts: [{name: config, mountPath: /etc/vpr, readOnly: true}]
          readinessProbe: {grpc: {port: 8086}, periodSeconds: 5}
          livenessProbe: {grpc: {port: 8086}, periodSeconds: 10, failureThreshold: 3}
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 2Gi}
      volumes:
        - name: config
          configMap: {name: vpr-config}
---
apiVersion: v1
kind: Service
metadata:
  name: router
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: router}
  ports: [{name: grpc, port: 50053, targetPort: 50053}]
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: router
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: router}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # Scale on fan-out load seen by Prometheus (needs prometheus-adapter), falling back to CPU.
    - type: Pods
      pods:
        metric: {name: vpr_rpc_requests_per_second}
        target: {type: AverageValue, averageValue: "50"}
    - type: Resource
      resource: {name: cpu, target: {type: Utilization, averageUtilization: 70}}
