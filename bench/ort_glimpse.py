"""One glimpse of perception.onnx on ONNX Runtime, one thread, batch 1: the comparison row of
bench/device.sh (never run by CI). Prints one JSON object: median, 10th and 90th percentile, us.

    python bench/ort_glimpse.py models/default/perception.onnx
"""
import json
import sys
import time

import numpy as np
import onnxruntime as ort

path = sys.argv[1]
repeat = int(sys.argv[2]) if len(sys.argv) > 2 else 2000
options = ort.SessionOptions()
options.intra_op_num_threads = 1
options.inter_op_num_threads = 1
options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
shapes = {i.name: i.shape for i in session.get_inputs()}
rng = np.random.default_rng(1)
view = rng.random(shapes["view"], dtype=np.float32)
move = np.zeros(shapes["previous_move"], dtype=np.float32)
move[0, 3] = 1.0
state = rng.uniform(-1, 1, shapes["state"]).astype(np.float32)
feeds = {"view": view, "previous_move": move, "state": state}
for _ in range(200):
    session.run(None, feeds)
times = []
for _ in range(repeat):
    start = time.perf_counter()
    session.run(None, feeds)
    times.append((time.perf_counter() - start) * 1e6)
times.sort()
at = lambda q: times[round((len(times) - 1) * q)]
print(json.dumps({"ort_glimpse_us": at(0.5), "ort_glimpse_us_p10": at(0.1), "ort_glimpse_us_p90": at(0.9),
                  "onnxruntime": ort.__version__}))
