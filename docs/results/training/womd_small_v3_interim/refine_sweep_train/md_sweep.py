"""MetaDrive reactive 2 Hz, refined HPP with RefineConfig overrides, on training scenarios."""
import json, sys, dataclasses, argparse
sys.argv, rest = sys.argv[:1], sys.argv[1:]
out, ckpt, overrides, files = rest[0], rest[1], json.loads(rest[2]), rest[3:]
import hpp.sim.planners as P
orig = P.refine_with_hpp_outputs
P.refine_with_hpp_outputs = lambda data_cfg, rc: orig(data_cfg, dataclasses.replace(rc, **overrides))
from hpp.cli import main
sys.exit(main(["simulate", "--sim", "metadrive", "--traffic", "reactive", "--data", *files, "--checkpoint", ckpt,
               "--planner", "hpp", "--refine", "--replan-hz", "2", "--threads", "1", "--quiet", "--out", out]))
