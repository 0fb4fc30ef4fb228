"""Per-vessel hull parameters from a directory: <vessel>.toml from `propwatch calibrate`,
else default.toml, else the book values."""

from pathlib import Path

from services.twin.otter_params import OtterParams, params_from_toml


class HullStore:
    def __init__(self, directory: str | None) -> None:
        self.directory = Path(directory) if directory else None

    def lookup(self, vessel: str) -> tuple[OtterParams, str]:
        """(params, source) with source "file" or "book"."""
        if self.directory is not None:
            for name in (f"{vessel}.toml", "default.toml"):
                path = self.directory / name
                if path.is_file():
                    return params_from_toml(path.read_text()), "file"
        return OtterParams(), "book"
