# Refreshes every city from the source stored with its gallery (`vpr gallery source CITY ...`, once):
# what is new is fetched, embedded through the embedders and published; the shards pick the version up
# (they watch the store). A city without a source fails its run, and the others still refresh.
apiVersion: batch/v1
kind: CronJob
metadata:
  name: gallery-refresh
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  schedule: "17 3 * * *"
  concurrencyPolicy: Forbid  # one refresh at a time: a slow one is never overtaken by the next
  startingDeadlineSeconds: 3600
  jobTemplate:
    spec:
      backoffLimit: 2
      template:
        metadata: {labels: {app.kubernetes.io/name: gallery-build}}  # the embedders' NetworkPolicy admits it
        spec:
          restartPolicy: Never
          containers:
            - name: refresh
              image: vpr:0.1.0
              command: ["sh", "-c"]
              env: [{name: VPR_CONFIG, value: /etc/vpr/vpr.toml}]  # the vpr-config ConfigMap (config.yaml)
              args:
                - >-
                  status=0;
                  for CITY in turin milan rome; do
                  vpr --store /data/gallery --embedder dns:///embedder:50051 --quiet gallery refresh "$CITY"
                  || status=1; done; exit $status
              volumeMounts:
                - {name: config, mountPath: /etc/vpr, readOnly: true}
                - {name: gallery, mountPath: /data/gallery}
              resources:
                requests: {cpu: 500m, memory: 1Gi}
          volumes:
            - name: gallery
              persistentVolumeClaim: {claimName: vpr-gallery}
            - name: config
              configMap: {name: vpr-config}
