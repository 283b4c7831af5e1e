"""Experts: pure pursuit, PID, route planner, the racing expert and the parking NMPC."""
