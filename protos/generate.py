"""Generate the Python gRPC stubs from protos/vpr/v1/*.proto into vpr/v1/ (the one way to make them).

python protos/generate.py           # regenerate in place
python protos/generate.py --check   # exit 1 when the checked-in stubs differ from a fresh run
"""

from __future__ import annotations

import filecmp
import sys
import tempfile
from pathlib import Path

from grpc_tools import protoc

ROOT = Path(__file__).resolve().parents[1]
PROTOS = ROOT / "protos"


def generate(out: Path) -> list[Path]:
    sources = sorted(str(p.relative_to(PROTOS)) for p in (PROTOS / "vpr" / "v1").glob("*.proto"))
    code = protoc.main(
        [
            "protoc",
            f"-I{PROTOS}",
            f"-I{Path(protoc.__file__).parent / '_proto'}",
            f"--python_out={out}",
            f"--pyi_out={out}",
            f"--grpc_python_out={out}",
            *sources,
        ]
    )
    if code != 0:
        raise SystemExit(f"protoc failed with exit code {code}")
    return sorted((out / "vpr" / "v1").glob("*_pb2*.py*"))


def main() -> int:
    target = ROOT / "vpr" / "v1"
    if "--check" in sys.argv:
        with tempfile.TemporaryDirectory() as scratch:
            fresh = {p.name: p for p in generate(Path(scratch))}
            current = {p.name: p for p in target.glob("*_pb2*.py*")}
            stale = sorted(set(fresh) ^ set(current)) + sorted(
                n for n in set(fresh) & set(current) if not filecmp.cmp(fresh[n], current[n], shallow=False)
            )
            if stale:
                print(f"stubs differ from protos/: {', '.join(stale)}; run python protos/generate.py")
                return 1
            print(f"{len(fresh)} stubs match protos/")
            return 0
    target.mkdir(parents=True, exist_ok=True)
    (target / "__init__.py").write_text('"""Generated gRPC stubs of package vpr.v1 (protos/generate.py)."""\n')
    written = generate(ROOT)
    print(f"wrote {len(written)} files to {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
