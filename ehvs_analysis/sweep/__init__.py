"""Sweeps: many closed-loop runs over uncertain plants and gains, in compiled blocks.

``spec`` reads a sweep file, ``sampling`` draws the rows, ``engine`` runs a block of
configurations in one compiled call, ``executors`` says where blocks run (local
processes or a dask cluster), ``store`` commits blocks to Parquet and resumes, and
``worst`` re-simulates the worst rows to run files.
"""
