"""Launching and supervising: launch files with their overrides and run-wide values, guarded child processes,
headless runs.
"""
