"""Embedded V2I co-simulator: procedural town, traffic, Sionna RT radio, Mitsuba LiDAR and cameras."""
