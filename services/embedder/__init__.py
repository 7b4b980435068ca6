"""Embedder tier: images in, descriptors out, over gRPC (vpr.v1.Embedder).

    python -m services.embedder            # configured by VPR_EMBEDDER_* environment variables

config.EmbedderSettings, server.create_server, servicer.EmbedderServicer, batcher.MicroBatcher,
backends.build_backend (a vpr.forward engine) and its probe. Clients use vpr.cluster.clients.EmbedderClient.
"""
