"""Calibration of a CDPR from its own run logs (``cdprctl identify``, docs/identify.md).

- :mod:`~cdprctl.identify.logdata`: the samples of a log (encoder lengths at each tag measurement).
- :mod:`~cdprctl.identify.problem`: parameters, residuals and their sparse Jacobian.
- :mod:`~cdprctl.identify.solve`: the starting point, ``least_squares`` and the analysis.
- :mod:`~cdprctl.identify.output`: the identified robot profile and the report.
- :mod:`~cdprctl.identify.excite`: the excitation poses and their servo runs.
- :mod:`~cdprctl.identify.believed`: a deliberately wrong profile, to test all this in simulation.
"""
