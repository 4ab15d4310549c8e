"""hivbdm: 3D structural displacement from a moving camera, two checkerboards and a tilt sensor."""

__version__ = "0.1.0"
