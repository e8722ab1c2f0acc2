"""The networks of DepthFormer (paper §3; docs/design.md: model)."""
