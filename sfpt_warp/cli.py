"""The ``sfpt`` command line: argument parsing only; every sub-command calls one library function.

Exit codes: 0 success, 1 internal error (a bug: please report it), 2 bad input or usage.
"""

from __future__ import annotations

import argparse
import sys

from .errors import InputError

EXIT_OK, EXIT_BUG, EXIT_INPUT = 0, 1, 2

EPILOG_MAIN = """\
examples:
  sfpt demo                                   # bundled characters and weights, offline, on CPU
  sfpt transfer --source-rest s_rest.obj --source-posed s_pose.obj --target t.glb --out t_posed.glb
  sfpt eval --datasets anny-test --out results/
  sfpt train --config configs/train_gpu.json  # in a clone of the repository
  sfpt --verbose demo                         # also Warp's own messages (start-up, kernel modules)

exit codes: 0 ok, 1 internal error, 2 bad input or usage
"""


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="pose bundled characters with bundled weights (offline, CPU)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  sfpt demo --out demo_out\n",
    )
    p.add_argument("--out", default="sfpt_demo", help="output folder (default: ./sfpt_demo)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    p.add_argument("--refine", action="store_true", help="also run test-time refinement")
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from .demo import run_demo

    run_demo(out_dir=args.out, device=args.device, refine=args.refine)
    return EXIT_OK


def _add_transfer(sub) -> None:
    p = sub.add_parser(
        "transfer",
        help="transfer a pose (or an animation) from a source character onto a target",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="""\
examples:
  # one pose, result as a mesh with exactly the target's vertices and faces
  sfpt transfer --source-rest src_rest.obj --source-posed src_pose.obj --target tgt.obj --out tgt_posed.obj
  # several frames -> an animated, skinned glTF of the target
  sfpt transfer --source-rest r.obj --source-posed f001.obj f002.obj f003.obj --target t.glb --out anim.glb
  # a folder of frames, refined, on the GPU
  sfpt transfer --source-rest r.obj --source-posed frames/ --target t.ply --out out.glb --refine --device cuda
  # also score how reliable the transfer looks (transferred back onto the source: --check)
  sfpt transfer --source-rest r.obj --source-posed pose.obj --target t.obj --out out.obj --check
  # and look at it: source | target at rest | result, coloured by part
  sfpt transfer --source-rest r.obj --source-posed pose.obj --target t.obj --out out.obj --preview out.png
  # one clip ("Run", or its index) of a character's animated glTF, at 24 fps, onto a target
  # (the file's bind pose is the source's rest unless --source-rest names another)
  sfpt transfer --source-posed hero.glb --clip Run --fps 24 --target t.glb --out run.glb
  # motion capture (BVH) onto a character: the clip is posed on anny's reference body first
  sfpt transfer --source-posed walk.bvh --target t.glb --out walk.glb

The output format follows the extension of --out: .obj, .ply (one file per frame when several
frames are given: name_0000.obj, ...) or .glb (a skinned, animated glTF 2.0 asset). A glTF or
OBJ target keeps its materials and textures in the .glb (an OBJ's textures where each vertex has
one texture coordinate); an OBJ target written to .obj is a posed copy of its own file
(materials, texture coordinates, polygons).
""",
    )
    p.add_argument("--source-rest", default=None,
                   help="source character at rest (mesh file); not with a BVH --source-posed; default for an "
                        "animated glTF --source-posed: that file's bind pose")
    p.add_argument(
        "--source-posed", required=True, nargs="+",
        help="source in the pose(s) to transfer: mesh file(s), a folder of frames, an animated glTF, or a "
             "BVH clip (CMU, Bandai Namco or Mixamo skeleton: posed on anny's reference body; needs the data extra)",
    )
    p.add_argument("--target", required=True, help="target character at rest (mesh file)")
    p.add_argument("--out", required=True, help="output file (.obj, .ply, .glb)")
    p.add_argument("--refine", action="store_true", help="test-time refinement of the part transforms")
    p.add_argument("--mirror", action="store_true",
                   help="also run the network on the pair mirrored left-right and average the two predictions "
                        "(on human bodies a little more accurate, on rigged characters a little less; less "
                        "stretching on both; ~1.8x the time)")
    p.add_argument("--skinning", default="linear", choices=("linear", "rotation"),
                   help="how the target is posed by its part transforms: linear (default: linear blend "
                        "skinning, the method's) or rotation (one blended rotation per vertex: no collapse "
                        "where parts turn far apart, e.g. a head spun round; a little less accurate "
                        "otherwise). A transfer warns when linear skinning collapses vertices")
    p.add_argument("--no-heading", action="store_true",
                   help="do not correct the heading: by default a source or target turned up to 30 degrees away "
                        "from the front axis (read off its left-right symmetry) is turned to face it for the "
                        "network, and the result back")
    travel = p.add_mutually_exclusive_group()
    travel.add_argument("--no-travel", action="store_true",
                        help="give the network the source as it is: by default a source that travels across "
                             "the floor (a walk) is transferred in place and its travel put back on the "
                             "target, scaled by the two hip heights")
    travel.add_argument("--in-place", action="store_true",
                        help="an in-place result: the source's travel is taken out for the network and not "
                             "put back (the target stays within ~0.2 of its height of its rest place)")
    p.add_argument("--influences", type=int, default=4, choices=(4, 8),
                   help="a .glb output: joints per vertex, 4 (default: what every engine reads) or 8 (closer "
                        "to the transferred meshes; not read by every engine, e.g. three.js)")
    p.add_argument("--skin-fit", default="motion", choices=("motion", "weights", "off"),
                   help="a .glb output: how its skin is made to land on the transferred meshes: motion "
                        "(default: the weights and the joints' animation fitted together; seconds per "
                        "hundred frames on large meshes), weights (the weights alone, the joints moving "
                        "exactly as the network's parts), off (the top weights renormalised)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument("--precision", default="auto", choices=("auto", "float32", "bfloat16"),
                   help="dtype of the network's largest products: auto (default) = bfloat16 on a CPU with "
                        "Intel AMX (~15%% faster, PMD within 0.002), float32 elsewhere")
    p.add_argument("--weights", default=None, help="model weights (.safetensors); default: bundled")
    p.add_argument("--clip", default=None, metavar="NAME|INDEX",
                   help="an animated glTF --source-posed: which of its clips (name, or 0-based index; "
                        "default: the first); a wrong one lists the file's clips")
    p.add_argument("--fps", type=float, default=None,
                   help="animations: frames per second (an animated glTF: its sampling rate, default "
                        "the file's keyframe rate; mesh frames: the output's rate, default 30)")
    p.add_argument("--smooth", type=float, default=None, help="animations: Gaussian sigma, in frames, of the temporal smoothing of the part "
                        "transforms (1 helps on held-out mocap, >= 2 flattens fast motion; default: none)")
    p.add_argument("--check", action="store_true",
                   help="cycle check: transfer the result back onto the source and print how far it lands "
                        "from the posed source (%% of its height; above 2 the transfer is likely unreliable "
                        "and a warning is printed); one more network pass per frame")
    p.add_argument("--preview", default=None, metavar="PNG",
                   help="also write a picture: source, target at rest and result, front and side views, "
                        "the target coloured by part (an animation: 4 evenly spaced frames)")
    p.add_argument("--up", default="+y", help="up axis of the input files (default +y)")
    p.add_argument("--front", default="+z", help="front axis of the input files (default +z)")
    p.set_defaults(func=_run_transfer)


def _run_transfer(args) -> int:
    from .transfer_cli import transfer_cli

    transfer_cli(args)
    return EXIT_OK


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="score methods on the test sets (metrics, baselines, tables, plots)", add_help=False)
    p.set_defaults(func=None, passthrough="eval")


def _add_train(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train the network from a config (checkpoints and resumes)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples (the configs/ folder of a clone of the repository):\n"
               "  sfpt train --config configs/train_gpu.json --out runs/main\n"
               "  sfpt train --config configs/train_free.json --out runs/free   # freely licensed data only\n"
               "  sfpt train --config configs/train_gpu_skinning.json --seed 43 --out runs/skinning_s43\n",
    )
    p.add_argument("--config", required=True, help="training config (JSON)")
    p.add_argument("--out", default=None, help="run folder (default: from the config)")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (after a checkpoint) after this long")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the data, the initialisation and the validation samples (default: the config's; resume with the same one)")
    p.set_defaults(func=_run_train)


def _run_train(args) -> int:
    from .train import train_from_config

    train_from_config(args.config, out_dir=args.out, max_minutes=args.max_minutes, seed=args.seed)
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sfpt",
        description="Skeleton-free pose transfer between 3D characters (SFPT with NVIDIA Warp kernels).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EPILOG_MAIN,
    )
    p.add_argument("--version", action="version", version=f"sfpt-warp {__import__('sfpt_warp').__version__}")
    p.add_argument("--verbose", action="store_true",
                   help="also print Warp's messages (its start-up banner and each kernel module it loads)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    _add_demo(sub)
    _add_transfer(sub)
    _add_eval(sub)
    _add_train(sub)
    return p


def _quiet_warp() -> None:
    """Warp's informational messages off for this process (its start-up banner and a line per kernel
    module loaded): the command prints what it did itself. Warnings and errors stay on; so does the
    note its native library prints where no CUDA driver is found. An application's choice: the
    library itself leaves Warp's settings alone."""
    import warp as wp

    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.20
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    else:
        wp.config.quiet = True


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--verbose"]:  # before the command: sfpt --verbose COMMAND ...
        argv = argv[1:]
    elif argv[:1] not in ([], ["-h"], ["--help"], ["--version"]):  # help needs no Warp
        _quiet_warp()
    if argv and argv[0] == "eval":
        try:
            from .evaluate.harness import main_eval
        except ImportError as e:  # pragma: no cover
            print(f"sfpt eval: not available ({e})", file=sys.stderr)
            return EXIT_BUG
        return _guard(lambda: main_eval(argv[1:]))
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_INPUT
    return _guard(lambda: args.func(args))


def _guard(fn) -> int:
    try:
        rc = fn()
        return EXIT_OK if rc is None else int(rc)
    except InputError as e:
        print(f"sfpt: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("sfpt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
