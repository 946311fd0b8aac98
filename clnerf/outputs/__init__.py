"""What a trained field gives back: views along camera paths, depth maps,
meshes and point clouds (and, as it comes, a viewer)."""
