"""Ray, for ``run.executor: ray``: joining or starting a cluster (:mod:`~pipeline.ray.cluster`), matcher actors
(:mod:`~pipeline.ray.actors`) and the dispatcher that feeds them pairs and writes their matches
(:mod:`~pipeline.ray.matching`). Imported only when asked for."""
