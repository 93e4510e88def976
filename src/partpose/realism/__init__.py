"""Sim-to-real image translation (seed 000's improved CycleGAN): renders -> target camera, labels untouched.

``networks`` (ResNet generator with optional hybrid attention, PatchGAN), ``losses`` (cycle, LSGAN, gradient),
``metrics`` (PSNR, SSIM, KID), ``patches`` (training crops), ``trainer`` (time-budgeted, resumable training),
``translate`` (apply a run to a BOP dataset; report). Only ``partpose.cli.realism`` imports this package.
"""
