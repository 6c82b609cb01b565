"""The frozen backbones a connector is attached to.

- `introspection`: what the injection needs from any causal LM or image-text-to-text model (embeddings, hidden
  size, token-aligned forward arguments), found through the generic transformers API.
- `loading`: `load_backbone(name)` for Hub ids, local folders, the embedded SmolLM2 GGUF and `tiny:*` test models.
- `dense_cache`: the de-quantised float32 copy of a GGUF backbone kept on disk, so later loads are fast.
- `tiny_models`: seeded random models and tokenizers built from tiny configs, for tests and CPU smoke runs.
"""
