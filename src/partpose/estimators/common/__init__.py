"""Maths shared by several stages (below them all): depth images to clouds, projected contours and colour lines,
PnP."""
