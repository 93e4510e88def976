"""Verify stage (``base.Verifier``): the calibrated confidence from contour, colour, shading and depth terms."""
