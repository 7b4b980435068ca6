# Who may reach whom. Everything is denied by default; only the gateway takes outside traffic, only the
# gateway (and the gallery build) reaches the embedders and the routers, only the routers reach the
# shards, and Prometheus reaches every tier's metrics port. With VPR_TLS_* set (vpr/cluster/tls.py), the
# tiers also authenticate each other by certificate, so a pod that slips past a policy is still refused.
# The probes use each tier's plaintext health port (8086, grpc.health.v1 alone), which no policy opens to
# any pod: the kubelet probes from the pod's own node, whose traffic network policies do not restrict.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: default-deny-ingress
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  podSelector: {}
  policyTypes: [Ingress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: gateway-from-anywhere
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  podSelector: {matchLabels: {app.kubernetes.io/name: gateway}}
  policyTypes: [Ingress]
  ingress:
    - ports: [{port: 8080, protocol: TCP}]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: embedder-from-gateway-and-builds
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  podSelector: {matchLabels: {app.kubernetes.io/name: embedder}}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {matchLabels: {app.kubernetes.io/name: gateway}}
        - podSelector: {matchLabels: {app.kubernetes.io/name: gallery-build}}
      ports: [{port: 50051, protocol: TCP}]
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/name: prometheus}}}]
      ports: [{port: 9100, protocol: TCP}]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: router-from-gateway
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  podSelector: {matchLabels: {app.kubernetes.io/name: router}}
  policyTypes: [Ingress]
  ingress:
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/name: gateway}}}]
      ports: [{port: 50053, protocol: TCP}]
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/name: prometheus}}}]
      ports: [{port: 9100, protocol: TCP}]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: shard-from-router
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  podSelector: {matchLabels: {app.kubernetes.io/name: shard}}
  policyTypes: [Ingress]
  ingress:
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/name: router}}}]
      ports: [{port: 50052, protocol: TCP}]
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/name: prometheus}}}]
      ports: [{port: 9100, protocol: TCP}]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: redis-from-the-tiers
  labels: {app.kubernetes.io/part-of: vpr}
spec:
  podSelector: {matchLabels: {app.kubernetes.io/name: redis}}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector: {matchLabels: {app.kubernetes.io/name: embedder}}
        - podSelector: {matchLabels: {app.kubernetes.io/name: gateway}}
        - podSelector: {matchLabels: {app.kubernetes.io/name: router}}
        - podSelector: {matchLabels: {app.kubernetes.io/name: shard}}
      ports: [{port: 6379, protocol: TCP}]
