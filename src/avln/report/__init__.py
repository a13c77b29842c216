"""``avln report``: a static page per run, to look at what the mechanisms did, episode by episode.

* :mod:`.data`: what the page shows, extracted from ``OUT.json`` + ``OUT.episodes.jsonl`` (tested without
  a browser);
* :mod:`.images`: the thumbnail sprites (one per viewpoint) and house plans written beside the page;
* :mod:`.page`: the HTML around the data, its script (``page.js``) and style (``page.css``).
"""

from .page import PageInfo, default_out, write_page

__all__ = ["PageInfo", "default_out", "write_page"]
