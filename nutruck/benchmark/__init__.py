"""The benchmark layer, above the engine and the metrics: the DET feasibility filter over many scenarios and
its kept list (:mod:`.kept_list`), and the resumable, Ray-scalable benchmark runner (:mod:`.runner`)."""
