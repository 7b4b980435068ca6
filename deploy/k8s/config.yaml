# deploy/vpr.toml, the configuration every tier and the gallery build read (mounted at /etc/vpr, named by
# VPR_CONFIG); tests/deploy/test_deploy.py holds this copy equal to the file. Or make it from the file:
#   kubectl create configmap vpr-config --from-file=vpr.toml=deploy/vpr.toml
# Secrets never go here: they are in vpr-secrets (secrets.yaml), read from the environment.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vpr-config
  labels: {app.kubernetes.io/part-of: vpr}
data:
  vpr.toml: |
    # The cluster's one configuration file: every tier (`python -m services.<tier> --config PATH`) and the CLI
    # (`vpr --config PATH`) read it, or the file named by VPR_CONFIG. `make demo`, deploy/docker-compose.yml and
    # Kubernetes (the vpr-config ConfigMap, deploy/k8s/config.yaml) all use this file.
    #
    # Keys are the settings' field names (services/settings.py and services/<tier>/config.py). The environment
    # overrides the file, so what differs per process or per deployment (hosts, ports, paths, a shard's city)
    # stays there; so do secrets, always: a password, token or URL with a password here stops every tier at start.
    # `vpr config show` prints the effective configuration, file and environment together.

    # The descriptor every embedder computes and every shard serves (vpr.descriptor.DescriptorSpec): one spec for
    # the whole cluster, or the shards refuse the embedders' queries.
    [descriptor]
    model_name = "lite0-gem"
    long_sides = [320, 512]
    engine = "onnxruntime"
    # Re-ranking's gallery local features: "full" (about 119 KB a 512² crop) or "compact" (about 7.4 KB, for
    # country-scale cities; its R@1 cost is under "Re-ranking and evaluation" in the README).
    local_features = "full"

    [shard]
    # Extract each new gallery version's missing local features in the background, so that the first re-ranked
    # searches find them cached.
    rerank_prepare = true
