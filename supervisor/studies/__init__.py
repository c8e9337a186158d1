"""Studies built on the runtime: the paper's experiments (reproduce), run diagnosis
(stability), speed-against-accuracy sweeps (bench) and their charts (plots, bench_plots)."""
