"""The foundation both sides of the project stand on: code that the firmware and the
offline tools share and that imports nothing from the project (docs/architecture.md)."""
