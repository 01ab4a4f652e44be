"""What every other part of the package relies on, and that relies on none of them: errors and exit codes
(:mod:`~pipeline.infra.failures`), paths kept under their roots (:mod:`~pipeline.infra.paths`), locks,
COLMAP in a child process (:mod:`~pipeline.infra.isolation`), the machine's capabilities
(:mod:`~pipeline.infra.hardware`), a unit's deadline, seeds and progress bars."""
