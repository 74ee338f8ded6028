"""What to cut: the camera-to-robot transform, and which spears become targets, in what order."""
