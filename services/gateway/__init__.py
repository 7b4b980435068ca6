"""The HTTP gateway: the product's only public door (FastAPI), talking to embedders and the router over gRPC.

settings = load_settings(GatewaySettings)  # services.settings; VPR_GATEWAY_* environment variables
app = create_app(settings)                 # services.gateway.app
uvicorn.run(app, host=settings.host, port=settings.port)   # what `python -m services.gateway` does
"""
