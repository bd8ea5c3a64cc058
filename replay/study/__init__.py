"""Studies: grids of simulated flights navigated and evaluated, as Ray tasks (`geonav study`).

`spec` reads a study file into its runs, `tasks` does one map or one run, `runner` executes
them (embedded Ray, a cluster, or in this process) and resumes, `report` pools the results.
"""
