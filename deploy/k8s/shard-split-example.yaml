# A city too big for one process, split into partitions (`vpr gallery build CITY SOURCE --partitions 3`, or
# `vpr gallery split CITY 3` for one already built): one StatefulSet whose pod N serves partition N, read
# from the pod-index label Kubernetes gives every StatefulSet pod. Keep replicas equal to the partition
# count; for two replicas of every partition, apply a second copy named shard-lombardy-b. The router finds
# each pod through its Redis registration, groups them by the partition their Info reports, and asks every
# partition for one version of the city (README "A city split into partitions").
apiVersion: v1
kind: Service
metadata:
  name: shard-lombardy
  labels: {app.kubernetes.io/name: shard, vpr/city: lombardy, app.kubernetes.io/part-of: vpr}
spec:
  clusterIP: None  # headless: the StatefulSet's pods keep their own names
  selector: {app.kubernetes.io/name: shard, vpr/city: lombardy}
  ports:
    - {port: 50052, name: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: shard-lombardy-a
  labels: {app.kubernetes.io/name: shard, vpr/city: lombardy, app.kubernetes.io/part-of: vpr}
spec:
  serviceName: shard-lombardy
  replicas: 3  # = the city's partitions
  podManagementPolicy: Parallel  # partitions load side by side, not one after another
  selector: {matchLabels: {app.kubernetes.io/name: shard, vpr/city: lombardy}}
  template:
    metadata:
      labels: {app.kubernetes.io/name: shard, vpr/city: lombardy}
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
            - {name: VPR_SHARD_CITY, value: lombardy}
            - name: VPR_SHARD_PARTITION
              valueFrom: {fieldRef: {fieldPath: "metadata.labels['apps.kubernetes.io/pod-index']"}}
            - {name: VPR_SHARD_EAGER_LOAD, value: "true"}
            - {name: VPR_SHARD_REGISTRY_REDIS_URL, value: "redis://redis:6379/0"}
            - name: POD_IP
              valueFrom: {fieldRef: {fieldPath: status.podIP}}
            - {name: VPR_SHARD_ADVERTISE_ADDRESS, value: "$(POD_IP):50052"}
          volumeMounts: [{name: gallery, mountPath: /data/gallery, readOnly: true}, {name: config, mountPath: /etc/vpr, readOnly: true}]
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
