"""python -m pointst3r_net {export,train,evaluate,track,golden,flops,pack,teacher,import-bundle,calibrate-vis,half} ..."""
import sys


def main():
    cmds = {
        "export": "pointst3r_net.export",
        "train": "pointst3r_net.train",
        "golden": "pointst3r_net.golden",
        "flops": "pointst3r_net.flops",
        "evaluate": "pointst3r_net.evaluate",
        "track": "pointst3r_net.track_dataset",
        "pack": "pointst3r_net.data:pack_main",
        "teacher": "pointst3r_net.teacher",
        "import-bundle": "pointst3r_net.onnx_import",
        "calibrate-vis": "pointst3r_net.calibrate",
        "half": "pointst3r_net.checkpoint:half_main",
    }
    if len(sys.argv) < 2 or sys.argv[1] not in cmds:
        print("usage: python -m pointst3r_net {" + ",".join(cmds) + "} [args]  (-h after a command for help)")
        sys.exit(2)
    import importlib

    name, _, fn = cmds[sys.argv[1]].partition(":")
    getattr(importlib.import_module(name), fn or "main")(sys.argv[2:])


if __name__ == "__main__":
    main()
