"""Sonar mapping: beams into the world, the voxel map, the debris report."""
