"""The procedural scene generator: geometry, textures, cameras and a ray caster."""
