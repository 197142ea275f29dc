"""The tools around runs: scoring (TUM files, summary.json), reports, MCAP recordings, replay, rates, Rerun drawing.
"""
