"""Print the project's requirements, one per line: its dependencies and its build backend's, from
pyproject.toml (the first argument, default ./pyproject.toml). deploy/build-images.sh downloads them and
deploy/Dockerfile installs them before the sources, so that a change to the code reuses that layer."""

import sys
import tomllib

with open(sys.argv[1] if len(sys.argv) > 1 else "pyproject.toml", "rb") as file:
    project = tomllib.load(file)
print("\n".join(project["project"]["dependencies"] + project["build-system"]["requires"]))
