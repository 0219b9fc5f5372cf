"""User text on its way into what browsers render: one escape for markdown, one cleanup for
notifications.

Anything a person typed, or that came from disk (dataset names, task texts, error messages that
quote them), goes through here before it reaches a `GuiMarkdownHandle`, a markdown table or a
notification:
- `md_escape(text)`: for markdown and tables. viser's client renders markdown with raw HTML
  enabled (an `<img>` in the text becomes an element in every page), so `&` `<` `>` become
  entities, and the punctuation that makes markup inline (backslash, backtick, `*` `_` `[` `]`
  `|` `~` `$` `#`) is backslash-escaped, as are a leading list marker and the `://` / `www.` of
  a would-be autolink: no emphasis, links, images, code spans, headings, list items or table
  cells from user text. Line breaks and control characters become spaces. It reads the same.
- `plain(text)`: for notifications. The stock client shows a notification's title and body as
  text (measured in Chromium with viser 1.1.1: `<i>` and `**` arrive as characters), so a
  markdown escape would show its backslashes; control characters become spaces and `<` `>` are
  replaced by `‹` `›` so no markup is ever sent, whatever a later client does with it.
Both cap the length at `app.limits.ECHO_MAX_CHARS` (an ellipsis marks the cut).
"""

from __future__ import annotations

import re
from typing import Final

from app.limits import ECHO_MAX_CHARS

_CONTROL: Final = re.compile(r"[\x00-\x1f\x7f-\x9f\u200e\u200f\u202a-\u202e\u2066-\u2069]")
_MD_INLINE: Final = re.compile(r"([\\`*_\[\]|~$#])")
_MD_LEADING: Final = re.compile(r"^(\s*(?:\d+)?)([-+.)])")  # a list item
_AUTOLINK: Final = re.compile(r"(?<=:)//|(?<=www)\.", re.IGNORECASE)
_EMPHASIS: Final = re.compile(r"\*\*|`")  # markdown our messages use, shown raw in a toast
_HTML: Final = {"&": "&amp;", "<": "&lt;", ">": "&gt;"}


def _cap(text: str, max_chars: int) -> str:
    return text if len(text) <= max_chars else text[: max_chars - 1] + "…"


def md_escape(text: object, max_chars: int = ECHO_MAX_CHARS) -> str:
    """`text` (str() of anything) safe to put inside markdown or a markdown table cell: shown
    as the same characters, never as markup."""
    s = _cap(_CONTROL.sub(" ", str(text)), max_chars)
    s = _MD_INLINE.sub(r"\\\1", s)
    s = _MD_LEADING.sub(lambda m: m.group(1) + "\\" + m.group(2), s)
    s = _AUTOLINK.sub(lambda m: "\\/\\/" if m.group(0) == "//" else "\\.", s)
    return "".join(_HTML.get(c, c) for c in s)


def plain(text: object, max_chars: int = ECHO_MAX_CHARS) -> str:
    """`text` for a notification's title or body (shown as text by the client): our own
    markdown emphasis (`**Saved**`, backticks) is dropped, since the toast would show it raw."""
    s = _CONTROL.sub(" ", str(text)).replace("<", "‹").replace(">", "›")
    s = _EMPHASIS.sub("", s)
    return _cap(s, max_chars)


__all__ = ["md_escape", "plain"]
