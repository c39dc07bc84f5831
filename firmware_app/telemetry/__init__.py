"""MAVLink telemetry. NED/FRD conversions live here and only here."""
