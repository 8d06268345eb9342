"""The training benchmarks, one module per thing measured; benchmarks/bench_training.py runs the first three
into benchmarks/results/training.{json,md}.

- loops: the shared set-up: data (ours cached, the peers' decode-every-sample loader), variants, model, Runner
- throughput: images/s of every variant, ablations, loader-only vs step, share of L_P + L_S
- memory: peak RSS of a step in a fresh process
- scaling: cache build, loader and training epoch against the number of frames
"""
