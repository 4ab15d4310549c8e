"""Sensor ingest plugins (entry-point group ``hivbdm.sensors``) and device emulators."""
