"""How far a mesh exported from a run on the built-in scene lies from the
scene's true surfaces (clnerf.outputs.surface_error), as one JSON line.

    python tools/mesh_accuracy.py RUN MESH.ply

RUN is the run folder (its config.json gives the seed that placed the
solids); distances are fractions of the box diagonal.
"""

import json
import sys
from pathlib import Path

import trimesh

from clnerf.outputs.surface_error import builtin_surface_error


def main(argv):
    run, mesh_file = Path(argv[0]), argv[1]
    record = json.loads((run / "config.json").read_text())
    if record["data"]["path"] is not None:
        sys.exit(f"{run}: trained on {record['data']['path']}, not the built-in scene")
    mesh = trimesh.load(mesh_file, process=False)
    error = builtin_surface_error(mesh.vertices, mesh.faces, record["train_config"]["seed"])
    print(json.dumps({"run": str(run), "mesh": mesh_file, "triangles": len(mesh.faces),
                      **error}))


if __name__ == "__main__":
    main(sys.argv[1:])
