"""python -m pointst3r_net {export,train,evaluate,track,golden,flops} ..."""
import sys


def main():
    cmds = {
        "export": "pointst3r_net.export",
        "train": "pointst3r_net.train",
        "golden": "pointst3r_net.golden",
        "flops": "pointst3r_net.flops",
        "evaluate": "pointst3r_net.evaluate",
        "track": "pointst3r_net.track_dataset",
    }
    if len(sys.argv) < 2 or sys.argv[1] not in cmds:
        print("usage: python -m pointst3r_net {" + ",".join(cmds) + "} [args]  (-h after a command for help)")
        sys.exit(2)
    import importlib

    mod = importlib.import_module(cmds[sys.argv[1]])
    mod.main(sys.argv[2:])


if __name__ == "__main__":
    main()
