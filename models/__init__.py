"""Model files of the work cell (SDF, model directives, package.xml) and trained weights."""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
WORKCELL_DIRECTIVES = "package://craniodrill/workcell.dmd.yaml"


def register_package(package_map) -> None:
    """Makes ``package://craniodrill/...`` resolve to this folder in a Drake PackageMap."""
    if not package_map.Contains("craniodrill"):
        package_map.AddPackageXml(str(MODELS_DIR / "package.xml"))
