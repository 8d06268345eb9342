"""Localization against an RGB-D map: keyframes, 2D-3D matches through depth, PnP-RANSAC, photometric refinement."""
