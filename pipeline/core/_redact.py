"""Redaction of secrets from text that is stored, logged or printed.

One rule, applied to campaign YAML before it goes into a store's attrs, to event messages and
to log records: the value of a key whose name says it is a secret, the userinfo of a URL, a
URL query parameter whose name says it is a secret, and AWS access key ids become ``***``.
Secrets belong in the environment or in Prefect blocks; this is the guard for the ones that
end up in a campaign file anyway. ``redact`` is idempotent, so hashes of redacted text agree.
"""

from __future__ import annotations

import re

MASK = "***"

# words that make a key name a secret: ``password``, ``smtp_password``, ``api_token``,
# ``aws_secret_access_key``, ``webhook_url``; a trailing ``key`` (``access_key``, ``api_key``,
# ``key``) too, but not ``keys``, ``keypoints`` or ``monkey``.
_SECRET_WORDS = frozenset({"secret", "password", "passwd", "pwd", "passphrase", "token",
                           "credential", "credentials", "apikey", "auth", "authorization",
                           "webhook", "signature", "sig"})
_CAMEL = re.compile(r"(?<=[a-z0-9])(?=[A-Z])")
_NOT_WORD = re.compile(r"[^a-z0-9]+")

# ``key: value`` (YAML, block or flow; the value a quoted string or a run up to a comment, a
# comma or a closing bracket) and ``KEY=value`` (environment style, up to a blank or ``&``).
_KEY_COLON = re.compile(
    r"""(?P<key>(?<![\w.-])[A-Za-z_][\w.-]*)(?P<sep>["']?[ \t]*:[ \t]+)"""
    r"""(?P<val>"(?:[^"\\\n]|\\.)*"|'[^'\n]*'|\$\{[A-Za-z_]\w*\}(?=[ \t]*(?:$|[,}\]]|[ \t]#))|[^\s,{}\[\]#|>&*!][^\n,}\]#]*?(?=[ \t]*(?:$|[,}\]]|[ \t]#)))""",
    re.MULTILINE)
# a block scalar (``password: |`` and the more-indented lines under it)
_KEY_BLOCK = re.compile(r"^(?P<indent>[ \t]*)(?P<dash>- )?(?P<key>[A-Za-z_][\w.-]*)(?P<sep>[ \t]*:[ \t]+)"
                        r"(?P<val>[|>][^\n]*\n(?:(?P=indent)[ \t]+[^\n]*(?:\n|$)|[ \t]*\n)*)",
                        re.MULTILINE)
_KEY_EQUALS = re.compile(r"(?P<key>(?<![\w.-])[A-Za-z_][\w.-]*)(?P<sep>=)(?P<val>\$\{[A-Za-z_]\w*\}|[^\s&;,}\]#'\"]+)")
_URL_USERINFO = re.compile(r"(?P<scheme>\b[A-Za-z][A-Za-z0-9+.-]*://)(?P<userinfo>[^/\s@'\"]+)@")
_URL_QUERY = re.compile(r"(?P<pre>[?&;])(?P<name>[A-Za-z_][\w.-]*)=(?P<val>[^&;#\s'\"]*)")
_AWS_KEY_ID = re.compile(r"\b(?:AKIA|ASIA)[A-Z0-9]{16}\b")
# a reference to an environment variable (``${SMTP_PASSWORD}``), expanded where it is used: it
# names the secret, it is not one, and masking it would lose the reference in a stored copy
_ENV_REF = re.compile(r"^[\"']?\$\{[A-Za-z_][A-Za-z0-9_]*\}[\"']?$")


def is_secret_key(name: str) -> bool:
    """Whether a key (``smtp_password``, ``AWS_SECRET_ACCESS_KEY``, ``apiToken``) names a secret."""
    words = [w for w in _NOT_WORD.split(_CAMEL.sub("_", name).lower()) if w]
    if not words:
        return False
    return words[-1] == "key" or any(w in _SECRET_WORDS for w in words)


def _mask_value(match: re.Match) -> str:
    if (not is_secret_key(match["key"]) or match["val"].strip("\"'") == MASK
            or _ENV_REF.match(match["val"])):
        return match[0]
    masked = MASK if match["sep"] == "=" else f'"{MASK}"'   # a bare * would start a YAML alias
    return f"{match['key']}{match['sep']}{masked}"


def _mask_block(match: re.Match) -> str:
    if not is_secret_key(match["key"]):
        return match[0]
    return f'{match["indent"]}{match["dash"] or ""}{match["key"]}{match["sep"]}"{MASK}"\n'


def _mask_query(match: re.Match) -> str:
    if not is_secret_key(match["name"]) or match["val"] == MASK or _ENV_REF.match(match["val"]):
        return match[0]
    return f"{match['pre']}{match['name']}={MASK}"


def _mask_userinfo(match: re.Match) -> str:
    password = match["userinfo"].split(":", 1)[-1]
    if _ENV_REF.match(password):
        return match[0]
    return f"{match['scheme']}{MASK}@"


def redact(text: str | None) -> str | None:
    """``text`` with every secret the rule recognises replaced by ``***`` (None stays None)."""
    if not text:
        return text
    text = redact_urls(text)
    text = _KEY_BLOCK.sub(_mask_block, text)
    text = _KEY_EQUALS.sub(_mask_value, text)
    return _KEY_COLON.sub(_mask_value, text)


def redact_urls(text: str) -> str:
    """Only the URL and key-id part of the rule: userinfo, secret query parameters, AWS key ids.
    For one-line error messages, whose ``field: explanation`` form is not a secret's value."""
    text = _URL_USERINFO.sub(_mask_userinfo, text)
    text = _URL_QUERY.sub(_mask_query, text)
    return _AWS_KEY_ID.sub(MASK, text)


class RedactingFilter:
    """A ``logging`` filter that applies :func:`redact` to every record's message."""

    def filter(self, record) -> bool:
        message = record.getMessage()
        cleaned = redact(message)
        if cleaned != message:
            record.msg, record.args = cleaned, None
        return True
