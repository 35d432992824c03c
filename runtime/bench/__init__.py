"""The benchmark (``runtime bench``): the only package that starts the runtime as a process and measures it.

    command           the CLI and the order of the parts
    plan              the flights and how long each part runs (full, ``--quick``)
    inference_timing  onnxruntime float32 / int8 / streaming per window; torch vs onnxruntime (a child
                      process: quadnet.trainer.torch_bench)
    accuracy          int8 vs float32 accuracy on the test flights (offline runner)
    processes         child processes pinned to the bench's CPUs; CPU time and memory from /proc
    scenario          replay publishers -> one runtime -> the subscriber, and the figures of one run
    subscriber        the independent subscriber process (receive time - window_end_ns per estimate)
    fleet_search      the largest fleet one runtime holds
    report            targets, the table, bench.json

The service (quadnet.runtime.edge, quadnet.runtime.core) never imports this package (a test checks);
quadnet.runtime.cli imports only ``command`` to register the subcommand, and ``command`` loads the rest when
the bench runs.
"""
