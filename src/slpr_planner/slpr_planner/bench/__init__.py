"""`slpr bench`: every method on every task of a scene under one budget, and the paper's tables.

runner.py runs method x task x seed (and the design-change scenarios) and collects one row per
run; report.py writes results.csv and report.md; plots.py the PNG figures; recording.py a Rerun
recording with every method's route per task.
"""
