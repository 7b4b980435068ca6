"""Embedder tier: images in, descriptors out, over gRPC (vpr.v1.Embedder).

    python -m services.embedder            # configured by VPR_EMBEDDER_* environment variables

config.EmbedderSettings, server.create_server, servicer.EmbedderServicer, batcher.MicroBatcher,
backends.TorchBackend / OnnxBackend. Clients use vpr.cluster.clients.EmbedderClient.
"""
