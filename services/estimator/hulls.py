"""Per-vessel hull parameters from a directory: <vessel>.toml from `propwatch calibrate`,
else default.toml, else the book values."""

from pathlib import Path

from services.twin.otter_params import OtterParams, params_from_toml


class HullStore:
    """Reads and validates every hull file once, at start: a bad file stops the worker there,
    with its name, rather than when its vessel first sends a command."""

    def __init__(self, directory: str | None) -> None:
        self.hulls: dict[str, OtterParams] = {}
        for path in sorted(Path(directory).glob("*.toml")) if directory else []:
            try:
                self.hulls[path.stem] = params_from_toml(path.read_text())
            except ValueError as error:
                raise ValueError(f"{path}: {error}") from None

    def lookup(self, vessel: str) -> tuple[OtterParams, str]:
        """(params, source) with source "file" or "book"."""
        for name in (vessel, "default"):
            if name in self.hulls:
                return self.hulls[name], "file"
        return OtterParams(), "book"
