# The only public door: HTTP behind an Ingress with TLS. Stateless apart from its database
# (URL in the vpr-secrets Secret) and the prediction store on the shared volume.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gateway
  labels: {app.kubernetes.io/name: gateway, app.kubernetes.io/part-of: vpr}
spec:
  replicas: 2
  selector: {matchLabels: {app.kubernetes.io/name: gateway}}
  template:
    metadata:
      labels: {app.kubernetes.io/name: gateway}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "8080"}
    spec:
      containers:
        - name: gateway
          image: vpr:0.1.0
          command: ["python", "-m", "services.gateway"]
          ports: [{containerPort: 8080, name: http}]
          env:
            - {name: VPR_CONFIG, value: /etc/vpr/vpr.toml}  # the vpr-config ConfigMap (config.yaml)
            - {name: VPR_GATEWAY_HOST, value: "0.0.0.0"}
            - {name: VPR_GATEWAY_PORT, value: "8080"}
            - {name: VPR_GATEWAY_EMBEDDER_ADDR, value: "dns:///embedder:50051"}
            - {name: VPR_GATEWAY_ROUTER_ADDR, value: "dns:///router:50053"}
            - {name: VPR_GATEWAY_STORE_ROOT, value: /data/gallery}
            - {name: VPR_GATEWAY_STORAGE_DIR, value: /data/gallery/.gateway}
            - {name: VPR_GATEWAY_REDIS_URL, value: "redis://redis:6379/2"}
            - {name: VPR_GATEWAY_COOKIE_SECURE, value: "true"}
            # The Ingress controller's pods, whose X-Forwarded-For/-Proto are believed: the pod network
            # (adjust to the cluster's pod CIDR). Without it every login would count against the controller.
            - {name: VPR_GATEWAY_TRUSTED_PROXIES, value: "10.0.0.0/8"}
            - name: VPR_GATEWAY_METRICS_TOKEN
              valueFrom: {secretKeyRef: {name: vpr-secrets, key: metrics-token}}
            - name: VPR_GATEWAY_DATABASE_URL
              valueFrom: {secretKeyRef: {name: vpr-secrets, key: database-url}}
            - name: VPR_GATEWAY_ADMIN_USERNAME
              valueFrom: {secretKeyRef: {name: vpr-secrets, key: first-admin-username}}
            - name: VPR_GATEWAY_ADMIN_PASSWORD
              valueFrom: {secretKeyRef: {name: vpr-secrets, key: first-admin-password}}
          volumeMounts: [{name: gallery, mountPath: /data/gallery}, {name: config, mountPath: /etc/vpr, readOnly: true}]
          readinessProbe: {httpGet: {path: /readyz, port: 8080}, periodSeconds: 5}
          livenessProbe: {httpGet: {path: /healthz, port: 8080}, periodSeconds: 10, failureThreshold: 3}
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 2Gi}
      volumes:
        - name: gallery
          persistentVolumeClaim: {claimName: vpr-gallery}
        - name: config
          configMap: {name: vpr-config}
---
apiVersion: v1
kind: Service
metadata:
  name: gateway
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  selector: {app.kubernetes.io/name: gateway}
  ports: [{name: http, port: 80, targetPort: 8080}]
---
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: gateway
  labels: {app.kubernetes.io/part-of: vpr}
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: 100m
spec:
  tls:
    - hosts: [vpr.example.org]
      secretName: vpr-tls
  rules:
    - host: vpr.example.org
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service: {name: gateway, port: {name: http}}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: gateway
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: gateway}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource: {name: cpu, target: {type: Utilization, averageUtilization: 70}}
