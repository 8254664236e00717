"""GWM-VLA model: Qwen3-VL with latent-action queries, a block-causal latent world model over VGGT-Omega
tokens, and a flow-matching action head (see docs and docs/design.md "Method")."""
