"""Running the stages: one scene's stage loop (:mod:`~pipeline.run.scene`), an IMC2025 dataset's
(:mod:`~pipeline.run.datasets`), the run loop over a whole input with its submission and time budget
(:mod:`~pipeline.run.runner`, :mod:`~pipeline.run.budget`), scenes as Ray tasks, what a run did
(:mod:`~pipeline.run.results`), and IMC2022's fundamental matrices (:mod:`~pipeline.run.fmatrix`)."""
