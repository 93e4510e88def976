"""Refine stage (``base.Refiner``): region (SRT3D) + edge + depth (ICG) Gauss-Newton on multi-hypothesis groups."""
