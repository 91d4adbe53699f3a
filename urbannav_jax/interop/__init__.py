"""Bridges to other frameworks: ``torch_import`` turns the authors' PyTorch checkpoints into run directories."""
