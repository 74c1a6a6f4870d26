"""Infrastructure: checkpoints (orbax, one format), device meshes and multi-host launch, metrics
(JSONL + TensorBoard), atomic host I/O with progress bars, and the LLM HTTP client."""
