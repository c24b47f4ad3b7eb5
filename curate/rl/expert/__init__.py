"""The per-object search expert (issue #29): candidates x (object, yaw) -> a columnar table.

- :mod:`curate.rl.expert.candidates`: the candidate space (passive, the scripted library, the
  #16 actor or any policy folder, and the per-pin pattern search);
- :mod:`curate.rl.expert.table`: ``curate expert``, which runs them on every (object, yaw) of a
  split with the early exit, on every core, into resumable Parquet shards;
- :mod:`curate.rl.expert.summary`: the oracle, the coverage and the winners (``summary.md``).

docs/expert.md describes the families, the table's columns and the search budget.
"""
