"""Offline trials (`tuner evaluate`) and gain tuning of the adaptive impedance controller."""
