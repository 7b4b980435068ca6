"""The client side of the gRPC cluster, in the library so that the CLI, the Python API, the gateway, the
launcher and the tests share it and the library never imports a service:

  request_id   the request id every downstream call carries (x-request-id)
  channels     one gRPC target over replicas, round_robin with health checking, retry-after
  clients      one client per service (EmbedderClient, BlockingEmbedderClient, ShardClient, RouterClient)
  requests     SearchOptions -> RouterSearchRequest, and the deadline a request is given (re-rank allowance)
  embedding    images -> descriptors in chunks spread over the embedder replicas
  discovery    the Redis shard-registration scheme, both sides
  remote       RemoteEmbedder and ClusterSearcher: the cluster behind VPR's embedder and searcher interfaces
"""
