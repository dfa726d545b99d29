"""Reporting: tables and plots with their intervals, from results CSVs."""
