"""Parameter studies: many co-simulations of one scenario, run on ``dask.distributed``.

The shipped study files are in ``cosim/studies/``. One module per concern, imports going down
this list (none goes up; nothing here is imported by the scenarios or the engines):

- :mod:`.execution`: run a study on Dask (client, tasks, timeouts, progress bar);
- :mod:`.outputs`: the output directory (journal, summaries, table, aggregate, figures);
- :mod:`.prepare`: a study resolved against its base scenario and FMUs, its fingerprint;
- :mod:`.worker`: one run in the calling process (what each Dask task does);
- :mod:`.figures`, :mod:`.tables`, :mod:`.aggregation`: study.json, runs.csv and the figures
  from the run records;
- :mod:`.expansion`: the runs (grid times samples, the draws, run ids, nominal values);
- :mod:`.schema`: the study file and its validation;
- :mod:`.records`: helpers of the JSON records.
"""
