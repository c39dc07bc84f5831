"""MAVLink telemetry (issue 6). NED/FRD conversions live here and only here."""
