"""The harvest loop and what it wires together (camera, models, geometry, the controller link)."""
