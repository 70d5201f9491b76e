"""The report application: ``simulate`` -> ``analyze`` -> ``write`` into ``reports/``.

It sits on top of the library (``ehvs_analysis``) and nothing in the library imports it.
Run it with ``python -m ehvs_analysis.report STAGE`` (the nox sessions do). Its studies,
one module each, are `ehvs_analysis.report.studies.STUDIES` (the protocol is in that
package's docstring); `pipeline` runs them, `writer` frames their sections.
"""
