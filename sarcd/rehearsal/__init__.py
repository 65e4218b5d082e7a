"""Rehearsing the daemon off the machine: the offline simulator and the two-process rig."""
