"""Networked policy gradient play in TorchRL."""
