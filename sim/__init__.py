"""Simulated camera, fault injection and the procedural scene generator (imports edge_app types)."""
