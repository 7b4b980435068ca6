# Gallery versions live on one shared volume: the build Job writes new versions, shards read them.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: vpr-gallery
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
