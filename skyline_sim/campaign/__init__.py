"""Campaigns: every claim over many seeds. A campaign is a grid of scenarios × seeds ×
variants (parameter and scenario overrides) run as independent tasks on Ray, cached by
what determines each run, and summarised as medians, p90s and bootstrap confidence
intervals with the goals they are held to (`skyline-gimbal campaign`,
docs/campaigns.md)."""
