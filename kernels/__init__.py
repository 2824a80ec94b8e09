"""Warp kernels of warpmb, imported as warpmb.kernels (pyproject maps this folder)."""
