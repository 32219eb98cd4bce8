"""rig_emulator package."""
