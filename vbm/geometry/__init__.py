"""Rigid and similarity geometry: rotations, SE(3)/Sim(3), quaternions, alignment, triangulation."""
