"""What a trained field gives back: views along camera paths (and, as they come, exports and a viewer)."""
