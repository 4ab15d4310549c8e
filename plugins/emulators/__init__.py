"""Device emulators: real protocols on loopback and pseudo-terminals."""
