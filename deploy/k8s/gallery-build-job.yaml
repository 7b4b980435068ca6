# One completion per city (JOB_COMPLETION_INDEX picks it); each sends its crops to the embedder
# Service, whose replicas share the work, then publishes a version that the shards pick up.
apiVersion: batch/v1
kind: Job
metadata:
  name: gallery-build
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  completionMode: Indexed
  completions: 3
  parallelism: 3
  backoffLimit: 2
  template:
    metadata: {labels: {app.kubernetes.io/name: gallery-build}}  # the embedders' NetworkPolicy admits it
    spec:
      restartPolicy: Never
      containers:
        - name: build
          image: vpr:0.1.0
          command: ["sh", "-c"]
          env: [{name: VPR_CONFIG, value: /etc/vpr/vpr.toml}]  # the vpr-config ConfigMap (config.yaml)
          args:
            - >-
              set -e; CITIES="turin milan rome";
              CITY=$(echo $CITIES | cut -d' ' -f$((JOB_COMPLETION_INDEX + 1)));
              vpr --store /data/gallery --embedder dns:///embedder:50051
              gallery update "$CITY" "/data/incoming/$CITY/panoramas.csv" --panoramas
              --pois "/data/incoming/$CITY/pois.csv"
          volumeMounts:
            - {name: config, mountPath: /etc/vpr, readOnly: true}
            - {name: gallery, mountPath: /data/gallery}
            - {name: gallery, mountPath: /data/incoming, subPath: incoming}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
      volumes:
        - name: gallery
          persistentVolumeClaim: {claimName: vpr-gallery}
        - name: config
          configMap: {name: vpr-config}
