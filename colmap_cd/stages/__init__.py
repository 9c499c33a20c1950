"""The pipeline's stages, one module each, named as its command (``registry.STAGES`` declares
them), with their shared skeleton (``stage.py``) and executors."""
