"""Drivers turn observations into controls: scripted experts, humans, neural policies."""
