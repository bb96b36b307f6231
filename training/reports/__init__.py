"""What the commands report.

Seed statistics, endpoints, Pareto fronts, the reproduce and iterate reports and their plots. Imports no
command module and no stage.
"""
