"""Fleets of logs: `sbw-can replay` over many logs at once, one log a task, on a local
Dask cluster or any Dask cluster by address (`pip install 'sbw-can[fleet]'`).

- `sbw_can.fleet.inputs`: files, directories and globs to the sorted list of logs;
- `sbw_can.fleet.task`: one log's replay as a row, what a worker runs (nothing crosses
  between processes but a path, the settings and the row);
- `sbw_can.fleet.table`: the fleet table's columns, its Parquet and CSV files, resume;
- `sbw_can.fleet.run`: the rows, serially in this process or on the cluster, in path order.
"""
