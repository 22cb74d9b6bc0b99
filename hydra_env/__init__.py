"""hydra-env: a PettingZoo benchmark environment for heterogeneous collaborative perception.

Layout and conventions: see DESIGN.md. Boxes are ``(N, 7)`` arrays ``x, y, z, l, w, h, yaw``
(z at the box centre, yaw CCW from +x); labels ``0 vehicle, 1 pedestrian, 2 truck``.
"""

__version__ = "0.1.0"

CLASS_NAMES: tuple[str, ...] = ("vehicle", "pedestrian", "truck")
"""Detection classes in label order (V2X-Real super-classes)."""
