"""Mailing the batch's new and changed reports (SMTP, optionally STARTTLS and AUTH).

Settings come from a TOML file (``--mail-config FILE``)::

    [smtp]
    host = "smtp.example.org"
    port = 587
    starttls = true
    user = "spinereport"
    password = "..."
    from = "spinereport@example.org"
    cafile = "/etc/ssl/certs/site-ca.pem"   # optional: CA bundle for STARTTLS

or, where the file does not say, from the environment: ``SPINEREPORT_SMTP_HOST``,
``_PORT``, ``_USER``, ``_PASSWORD``, ``_STARTTLS`` (1/0, true/false), ``_FROM`` and
``_CAFILE``. Defaults: port 25 (587 with STARTTLS), no AUTH, sender
``spinereport@<host name>``. A password is never written to a log or a message.
"""
from __future__ import annotations

import os
import smtplib
import socket
import ssl
import tomllib
from dataclasses import dataclass, field
from email.message import EmailMessage
from pathlib import Path

__all__ = ["MailConfig", "MailConfigError", "MailError", "load_config", "batch_message", "send"]

#: Attachments larger than this in total (bytes) are listed instead of attached.
MAX_ATTACH_BYTES = 20 * 1024 * 1024


class MailConfigError(ValueError):
    """The mail settings are missing or malformed; the message names the setting."""


class MailError(RuntimeError):
    """The message could not be sent."""


@dataclass(frozen=True)
class MailConfig:
    """SMTP settings. ``password`` is not shown by ``repr``."""

    host: str
    port: int = 25
    starttls: bool = False
    user: str = ""
    password: str = field(default="", repr=False)
    sender: str = ""
    cafile: str = ""
    timeout_s: float = 30.0


def _bool(value, where) -> bool:
    if isinstance(value, bool):
        return value
    s = str(value).strip().lower()
    if s in ("1", "true", "yes", "on"):
        return True
    if s in ("0", "false", "no", "off", ""):
        return False
    raise MailConfigError(f"{where}: must be true or false, got {value!r}")


def load_config(path=None, *, environ=None) -> MailConfig:
    """Mail settings from ``path`` (TOML, ``[smtp]`` table) over the environment.

    Raises
    ------
    MailConfigError
        No host, an unreadable file, a bad port or flag.
    """
    env = os.environ if environ is None else environ
    cfg = {}
    where = "SPINEREPORT_SMTP_*"
    if path is not None:
        where = str(path)
        try:
            data = tomllib.loads(Path(path).read_text())
        except OSError as exc:
            raise MailConfigError(f"{path}: cannot read the mail configuration ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise MailConfigError(f"{path}: not valid TOML ({exc})") from None
        cfg = data.get("smtp", data)
        if not isinstance(cfg, dict):
            raise MailConfigError(f"{path}: [smtp] must be a table")

    def get(key):
        if key in cfg:
            value = cfg[key]
            want = {"port": int, "starttls": bool}.get(key, str)
            if not isinstance(value, want) or (want is int and isinstance(value, bool)):
                kind = {int: "a number", bool: "true or false", str: "a string"}[want]
                raise MailConfigError(f"{where}: [smtp] {key} must be {kind}, got {value!r}")
            return value
        return env.get(f"SPINEREPORT_SMTP_{key.upper()}")

    host = get("host")
    if not host:
        raise MailConfigError(f"{where}: no SMTP host (set [smtp] host or SPINEREPORT_SMTP_HOST)")
    starttls = _bool(get("starttls") or False, "smtp starttls")
    port = get("port")
    try:
        port = int(port) if port not in (None, "") else (587 if starttls else 25)
    except (TypeError, ValueError):
        raise MailConfigError(f"{where}: SMTP port must be a number, got {port!r}") from None
    if not 0 < port < 65536:
        raise MailConfigError(f"{where}: SMTP port must be 1..65535, got {port}")
    user, password = str(get("user") or ""), str(get("password") or "")
    if password and not user:
        raise MailConfigError(f"{where}: an SMTP password is given without a user")
    sender = str(get("from") or f"spinereport@{socket.getfqdn() or 'localhost'}")
    return MailConfig(str(host), port, starttls, user, password, sender, str(get("cafile") or ""))


def _summary_text(summary) -> str:
    c = summary.counts()
    lines = [f"spinereport {summary.software_version} batch of {summary.created}",
             f"root: {summary.root}", f"output: {summary.out}",
             f"{len(summary.rows)} cases: {c['ok']} ok, {c['failed']} failed, {c['unreadable']} unreadable, "
             f"{c['error']} crashed; {c['unchanged']} unchanged since the last run.", "",
             "New or changed cases:" if summary.changed else "No case is new or changed."]
    for r in summary.changed:
        worst = r["worst_d_mean_mm"]
        lines.append(f"  {r['name']}: {r['status']}, {r['levels_ok']}/{r['levels_total']} levels fitted"
                     + (f", worst D_mean {worst:.3f} mm ({r['worst_level']})" if worst is not None else "")
                     + (f" — {r['message']}" if r["message"] else ""))
        for reg, s in r["regions"].items():
            rm = " ".join("–" if v is None else f"{v:.2f}" for v in (s.get("rmse") or []))
            lines.append(f"      {reg} vs {s['reference']} RMSE (rx ry rz °, tx ty tz mm): {rm}")
    return "\n".join(lines) + "\n"


def batch_message(summary, *, sender: str, to) -> EmailMessage:
    """The mail of a batch: the summary as text, the PDFs of the new or changed cases and
    ``summary.json`` attached.

    Parameters
    ----------
    summary : spinereport.batch.BatchSummary
    sender : str
    to : sequence of str
    """
    to = [to] if isinstance(to, str) else list(to)
    if not to:
        raise ValueError("no recipient")
    msg = EmailMessage()
    c = summary.counts()
    bad = c["failed"] + c["unreadable"] + c["error"]
    msg["Subject"] = (f"spinereport: {len(summary.changed)} new or changed case(s)"
                      + (f", {bad} with failures" if bad else ""))
    msg["From"] = sender
    msg["To"] = ", ".join(to)
    body = _summary_text(summary)
    out = Path(summary.out)
    attached, skipped, total = [], [], 0
    for r in summary.changed:
        if "pdf" not in r["links"]:
            continue
        rel = f"{r['dir']}/report.pdf"        # the links are URL-encoded; the directory is not
        p = out / rel
        size = p.stat().st_size
        if total + size > MAX_ATTACH_BYTES:
            skipped.append(rel)
            continue
        total += size
        attached.append((p, f"{r['dir']}.pdf"))
    if skipped:
        body += "\nNot attached (too large in total): " + ", ".join(skipped) + "\n"
    msg.set_content(body)
    for p, fname in attached:
        msg.add_attachment(p.read_bytes(), maintype="application", subtype="pdf", filename=fname)
    sj = out / "summary.json"
    if sj.is_file():
        msg.add_attachment(sj.read_bytes(), maintype="application", subtype="json",
                           filename="summary.json")
    return msg


def send(message: EmailMessage, config: MailConfig) -> None:
    """Send ``message`` with ``config``; STARTTLS (certificate checked) before AUTH.

    Raises
    ------
    MailError
        Connection, TLS, authentication or delivery failures, with the server's words.
    """
    try:
        with smtplib.SMTP(config.host, config.port, timeout=config.timeout_s) as smtp:
            smtp.ehlo()
            if config.starttls:
                ctx = ssl.create_default_context(cafile=config.cafile or None)
                smtp.starttls(context=ctx)
                smtp.ehlo()
            if config.user:
                smtp.login(config.user, config.password)
            refused = smtp.send_message(message)
    except (smtplib.SMTPException, ssl.SSLError, OSError) as exc:
        raise MailError(f"SMTP {config.host}:{config.port}: {exc}") from None
    if refused:
        raise MailError(f"recipients refused: {', '.join(refused)}")
