"""Localization from the camera: LED detection and tracking."""
