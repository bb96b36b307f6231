"""Writing a version's dataset card and Croissant metadata into the store (their content: :mod:`.card`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

from safelane.core.errors import SafelaneError, first_line

from .card import card_markdown, card_paths, croissant_metadata
from .episodes import (
    index_summary,
)
from .ids import DatasetId

if TYPE_CHECKING:  # pragma: no cover - typing only
    pass


class Cards:
    """Card writes (mixed into :class:`~.store.DatasetStore`)."""

    def write_card_or_warn(self, ident: str) -> None:
        """Write a just-published version's card; a failure is a warning (the version is published)."""
        try:
            self.write_card(ident)
        except (SafelaneError, OSError, pa.ArrowException) as exc:
            sys.stderr.write(f"warning: {ident} is published but its dataset card was not written "
                             f"({first_line(exc)}); run `datasets card {ident}`\n")

    def write_card(self, text: str | DatasetId) -> tuple[str, str]:
        """Write the version's dataset card and Croissant metadata (:mod:`.card`); returns their paths.

        Idempotent: the files are derived from the manifest and the episode index alone.
        """
        ident = self.resolve(text)
        manifest = self.manifest(ident)
        files = [e.path for e in manifest.files]
        summary = index_summary(self.episodes(ident))
        directory = self._dir(ident.name)
        readme = card_markdown(manifest, self.lineage_text(ident), summary, files)
        description = (f"{manifest.rows} transitions in {manifest.episodes} episodes of a simulated "
                       f"three-lane highway (policy {manifest.provenance.get('policy', 'unknown')}), "
                       "recorded by safelane")
        url = f"{self.uri}/{ident.name}" if self.s3 is not None else Path(self._dir(ident.name)).as_uri()
        metadata = croissant_metadata(manifest, files, url, description)
        self._local_dirs(ident.name, "tmp")
        readme_path, croissant_path = card_paths(directory, ident.version)
        self._write_durably(readme_path, readme.encode())
        self._write_durably(croissant_path, json.dumps(metadata, indent=1).encode())
        return readme_path, croissant_path
