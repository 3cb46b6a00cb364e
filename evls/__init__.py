"""EVLS — the External Vision Localization System.

One overhead fish-eye camera, eight floating and hanging markers, a depth/IMU serial line and an
IMAGENEX 831L sonar give an underwater robot's pose in the tank and a 3D map of what its sonar saw.
"""

__version__ = "0.1.0"
