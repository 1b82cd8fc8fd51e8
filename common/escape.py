"""The one escaping / whitelisting function per output language for text that comes from an input file.

Anything read from a model or another untrusted file (ONNX node, tensor and graph names, producer, doc
strings, metadata, file names) reaches generated C, XML, HTML or a path only through these functions:

- :func:`safe_label`: a short label of whitelisted characters ``[A-Za-z0-9_ .-]`` (everything else becomes
  ``_``, length capped). The only form in which model-derived names appear in generated C (comments);
  also the form they take in manifests, logs and documentation.
- :func:`c_comment_text`: text placed inside a C ``/* ... */`` comment (a :func:`safe_label`: no ``*/``, no
  newline, no backslash, no ``?`` (trigraphs), no ``#``).
- :func:`c_string_literal`: a complete C string literal ``"..."``; whitelisted characters kept, every other
  byte of the UTF-8 text written as a three-digit octal escape (so no ``"``, ``\\``, ``?``, newline or NUL).
- :func:`c_identifier`: checks that an identifier *we* generate is a plain C identifier (identifiers are never
  made from model text).
- :func:`xml_text` / :func:`xml_attribute`: XML 1.0 character data / a quoted attribute value; characters
  XML 1.0 cannot carry (NUL and other C0 controls, lone surrogates, U+FFFE/U+FFFF) become U+FFFD.
- :func:`html_text`: HTML text or attribute content (the same character cleaning, then ``& < > " '``).
- :func:`file_name_component`: one path component (no separator, no ``..``, no leading dot, capped).

Every function caps the length (``max_len``; a cut is marked with ``...``) so a megabyte-long name cannot
make a megabyte-long comment, attribute or file name.
"""

from __future__ import annotations

import re

__all__ = ["safe_label", "c_comment_text", "c_string_literal", "c_identifier", "xml_text", "xml_attribute",
           "html_text", "file_name_component", "DEFAULT_MAX_LEN"]

#: Default cap on the characters kept from one untrusted string.
DEFAULT_MAX_LEN = 80

_LABEL_OK = re.compile(r"[^A-Za-z0-9_ .\-]")
_FILE_OK = re.compile(r"[^A-Za-z0-9_.\-]")
_C_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
# XML 1.0 Char: #x9 | #xA | #xD | [#x20-#xD7FF] | [#xE000-#xFFFD] | [#x10000-#x10FFFF]
_XML_BAD = re.compile("[^\t\n\r\u0020-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")
_C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if inline int long "
    "register restrict return short signed sizeof static struct switch typedef union unsigned void volatile while "
    "_Bool _Complex _Imaginary".split())


def _text(value: object) -> str:
    """``value`` as str (bytes decoded as UTF-8 with replacement: ONNX strings may be any bytes)."""
    if isinstance(value, (bytes, bytearray)):
        return bytes(value).decode("utf-8", errors="replace")
    return str(value)


def _cap(text: str, max_len: int) -> str:
    if max_len < 4:
        raise ValueError(f"max_len = {max_len}: expected at least 4")
    return text if len(text) <= max_len else text[:max_len - 3] + "..."


def safe_label(value: object, max_len: int = DEFAULT_MAX_LEN) -> str:
    """``value`` reduced to the characters ``[A-Za-z0-9_ .-]`` (others replaced by ``_``), at most
    ``max_len`` characters; ``"_"`` for an empty value."""
    text = _LABEL_OK.sub("_", _cap(_text(value), max_len))
    return text or "_"


def c_comment_text(value: object, max_len: int = DEFAULT_MAX_LEN) -> str:
    """Text that is safe anywhere inside a C block comment (and on one line): :func:`safe_label`."""
    return safe_label(value, max_len)


def c_string_literal(value: object, max_len: int = 256) -> str:
    """A C string literal (with its quotes) holding ``value``: ``[A-Za-z0-9_ .-]`` kept, every other byte of
    its UTF-8 encoding as an octal escape ``\\ooo`` (always three digits, so the next character can never
    extend it); at most ``max_len`` characters of ``value``."""
    out = []
    for ch in _cap(_text(value), max_len):
        if _LABEL_OK.match(ch) is None:
            out.append(ch)
        else:
            out.extend(f"\\{b:03o}" for b in ch.encode("utf-8", errors="replace"))
    return '"' + "".join(out) + '"'


def c_identifier(name: str, max_len: int = 63) -> str:
    """``name`` if it is a plain ASCII C identifier (not a keyword, at most ``max_len`` characters);
    ``ValueError`` naming it otherwise. For identifiers we build; model text never becomes one."""
    if not isinstance(name, str) or not _C_IDENT.match(name) or name in _C_KEYWORDS or len(name) > max_len:
        raise ValueError(f"{name!r} is not a C identifier (expected [A-Za-z_][A-Za-z0-9_]*, at most {max_len} "
                         "characters, not a C keyword)")
    return name


def _xml_chars(value: object, max_len: int) -> str:
    return _XML_BAD.sub("\ufffd", _cap(_text(value), max_len))


def xml_text(value: object, max_len: int = 4096) -> str:
    """XML 1.0 character data for ``value`` (element content): ``& < >`` escaped, ``]]>`` cannot occur raw,
    characters XML cannot carry replaced by U+FFFD."""
    return _xml_chars(value, max_len).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def xml_attribute(value: object, max_len: int = 4096) -> str:
    """A double-quoted XML 1.0 attribute value (quotes included) for ``value``; newlines and tabs written as
    character references so they survive attribute-value normalisation."""
    text = xml_text(value, max_len).replace('"', "&quot;").replace("'", "&apos;")
    return '"' + text.replace("\t", "&#9;").replace("\n", "&#10;").replace("\r", "&#13;") + '"'


def html_text(value: object, max_len: int = 4096) -> str:
    """HTML text (or quoted attribute content) for ``value``: ``& < > " '`` escaped, control characters
    replaced by U+FFFD, so no tag, entity or attribute can come from ``value``."""
    text = _xml_chars(value, max_len)
    return (text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")
            .replace("'", "&#x27;"))


def file_name_component(value: object, max_len: int = 64) -> str:
    """One file-name component for ``value``: ``[A-Za-z0-9_.-]`` only (others ``_``), no leading dot (so
    never ``.`` / ``..`` / hidden), at most ``max_len`` characters, ``"_"`` when nothing is left."""
    text = _FILE_OK.sub("_", _cap(_text(value), max_len))
    if text.startswith("."):
        text = "_" + text[1:]
    return text or "_"
