"""Headless runs of the learner, for the paper's figures and the operators' checks:
experiments (:mod:`app.experiments.sweep`, their tasks :mod:`app.experiments.tasks`, their
reports :mod:`app.experiments.report`), the calibration of the posterior
(:mod:`app.experiments.calibration`), the learner's benchmarks
(:mod:`app.experiments.bench_learner`), the domains' reference returns
(:mod:`app.experiments.references`) and the CSV writers every file of tpq goes through
(:mod:`app.experiments.spreadsheet`)."""
