"""robosuite simulation: environments, scripted experts, rendering and camera projection."""
