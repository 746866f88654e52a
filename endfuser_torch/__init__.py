"""EnDfuser in PyTorch: the reference model the parity tests check the Rust runtime against, and the tools that
scale training beyond one device (TF++ checkpoint conversion, a streaming TF++-layout loader, a torchrun trainer and
a parity-gated export to the node's safetensors + YAML format)."""
