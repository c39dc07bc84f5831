"""Register- and packet-level device emulators fed by the physics."""
