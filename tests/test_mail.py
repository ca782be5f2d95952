"""Mail of a batch through a real SMTP server on 127.0.0.1 (aiosmtpd): plain + AUTH, and
STARTTLS with a self-signed certificate made in the test (openssl command line; the
``cryptography`` package is not installed)."""
from __future__ import annotations

import email
import email.policy
import socket
import ssl
import subprocess
from pathlib import Path

import pytest
from aiosmtpd.controller import Controller
from aiosmtpd.smtp import AuthResult

from report_helpers import fake_run_to_dir
from spinereport import batch, mail
from synthetic import write_case


class Inbox:
    def __init__(self):
        self.messages = []

    async def handle_DATA(self, server, session, envelope):
        self.messages.append((envelope.mail_from, list(envelope.rcpt_tos), envelope.content,
                              session.authenticated, session.ssl is not None))
        return "250 OK"


class Auth:
    def __init__(self):
        self.logins = []

    def __call__(self, server, session, envelope, mechanism, auth_data):
        ok = auth_data.login == b"reporter" and auth_data.password == b"s3cret"
        self.logins.append((mechanism, auth_data.login, ok))
        return AuthResult(success=ok)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def batch_out(tmp_path_factory):
    """A batch of two cases (one with a failed level) with PDFs, run with the stand-in fit."""
    tmp = tmp_path_factory.mktemp("mailbatch")
    write_case(tmp / "cases" / "m1", levels=("L4", "L5"), seed=1)
    write_case(tmp / "cases" / "m2", levels=("L4", "L5"), seed=2)
    (tmp / "cases" / "m2" / "FAILLEVEL").write_text("")
    s = batch.run_batch(tmp / "cases", tmp / "out", jobs=2, runner=fake_run_to_dir,
                        options={"report": True}, progress=False)
    assert all((tmp / "out" / n / "report.pdf").is_file() for n in ("m1", "m2"))
    return s


def _parse(content):
    return email.message_from_bytes(content, policy=email.policy.default)


def test_plain_smtp_with_auth(batch_out):
    inbox, auth = Inbox(), Auth()
    port = _free_port()
    ctl = Controller(inbox, hostname="127.0.0.1", port=port, authenticator=auth,
                     auth_require_tls=False)
    ctl.start()
    try:
        cfg = mail.load_config(environ={"SPINEREPORT_SMTP_HOST": "127.0.0.1", "SPINEREPORT_SMTP_PORT": str(port),
                                        "SPINEREPORT_SMTP_USER": "reporter", "SPINEREPORT_SMTP_PASSWORD": "s3cret",
                                        "SPINEREPORT_SMTP_FROM": "spine@lab.example"})
        assert "s3cret" not in repr(cfg)
        msg = mail.batch_message(batch_out, sender=cfg.sender, to=["a@clinic.example", "b@clinic.example"])
        mail.send(msg, cfg)
    finally:
        ctl.stop()
    assert auth.logins and auth.logins[-1][2]
    (sender, rcpts, content, authed, tls), = inbox.messages
    assert sender == "spine@lab.example" and rcpts == ["a@clinic.example", "b@clinic.example"]
    assert authed and not tls
    m = _parse(content)
    assert "2 new or changed case(s), 1 with failures" in m["Subject"]
    body = m.get_body(("plain",)).get_content()
    assert "m1: ok, 2/2 levels fitted" in body and "m2: failed, 1/2 levels fitted" in body
    assert "lumbar vs L5 RMSE" in body
    att = {p.get_filename(): p for p in m.iter_attachments()}
    assert set(att) == {"m1.pdf", "m2.pdf", "summary.json"}
    pdf = att["m1.pdf"].get_content()
    assert pdf.startswith(b"%PDF") and pdf == (Path(batch_out.out) / "m1" / "report.pdf").read_bytes()


def test_no_server_is_a_mail_error(batch_out):
    cfg = mail.MailConfig("127.0.0.1", _free_port(), sender="s@x", timeout_s=5)
    with pytest.raises(mail.MailError, match="127.0.0.1"):
        mail.send(mail.batch_message(batch_out, sender="s@x", to="a@b"), cfg)


@pytest.fixture(scope="module")
def self_signed(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    key, cert = d / "key.pem", d / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key),
                    "-out", str(cert), "-days", "1", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True)
    return key, cert


def test_starttls_then_auth(batch_out, self_signed, tmp_path):
    key, cert = self_signed
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.load_cert_chain(cert, key)
    inbox, auth = Inbox(), Auth()
    port = _free_port()
    ctl = Controller(inbox, hostname="127.0.0.1", port=port, tls_context=ctx, require_starttls=True,
                     authenticator=auth, auth_require_tls=True)
    ctl.start()
    try:
        conf = tmp_path / "mail.toml"
        conf.write_text(f'[smtp]\nhost = "127.0.0.1"\nport = {port}\nstarttls = true\nuser = "reporter"\n'
                        f'password = "s3cret"\nfrom = "spine@lab.example"\ncafile = "{cert}"\n')
        cfg = mail.load_config(conf, environ={})
        mail.send(mail.batch_message(batch_out, sender=cfg.sender, to="c@clinic.example"), cfg)
        # the certificate is checked: without its CA the handshake fails
        untrusted = mail.MailConfig("127.0.0.1", port, starttls=True, user="reporter", password="s3cret",
                                    sender="s@x")
        with pytest.raises(mail.MailError, match="certificate"):
            mail.send(mail.batch_message(batch_out, sender="s@x", to="c@clinic.example"), untrusted)
        # and the server refuses mail without STARTTLS
        plain = mail.MailConfig("127.0.0.1", port, sender="s@x")
        with pytest.raises(mail.MailError):
            mail.send(mail.batch_message(batch_out, sender="s@x", to="c@clinic.example"), plain)
    finally:
        ctl.stop()
    (sender, rcpts, content, authed, tls), = inbox.messages
    assert tls and authed and rcpts == ["c@clinic.example"]
    assert {p.get_filename() for p in _parse(content).iter_attachments()} == {"m1.pdf", "m2.pdf", "summary.json"}


def test_config_errors(tmp_path):
    with pytest.raises(mail.MailConfigError, match="SMTP host"):
        mail.load_config(environ={})
    with pytest.raises(mail.MailConfigError, match="port"):
        mail.load_config(environ={"SPINEREPORT_SMTP_HOST": "h", "SPINEREPORT_SMTP_PORT": "x"})
    with pytest.raises(mail.MailConfigError, match="true or false"):
        mail.load_config(environ={"SPINEREPORT_SMTP_HOST": "h", "SPINEREPORT_SMTP_STARTTLS": "maybe"})
    with pytest.raises(mail.MailConfigError, match="cannot read"):
        mail.load_config(tmp_path / "none.toml", environ={})
    (tmp_path / "bad.toml").write_text("[smtp\n")
    with pytest.raises(mail.MailConfigError, match="TOML"):
        mail.load_config(tmp_path / "bad.toml", environ={})
    c = mail.load_config(environ={"SPINEREPORT_SMTP_HOST": "h", "SPINEREPORT_SMTP_STARTTLS": "1"})
    assert c.port == 587 and c.starttls and not c.user
    # the file wins over the environment
    (tmp_path / "m.toml").write_text('[smtp]\nhost = "file-host"\n')
    assert mail.load_config(tmp_path / "m.toml", environ={"SPINEREPORT_SMTP_HOST": "env"}).host == "file-host"


def test_cli_batch_mails_the_summary(tmp_path):
    """``spinereport batch --mail-to`` end to end (an unreadable case: quick, still mailed)."""
    from spinereport.cli import main

    (tmp_path / "cases" / "broken").mkdir(parents=True)
    (tmp_path / "cases" / "broken" / "case.toml").write_text('modality = "pet"\n')
    inbox = Inbox()
    port = _free_port()
    ctl = Controller(inbox, hostname="127.0.0.1", port=port)
    ctl.start()
    try:
        conf = tmp_path / "mail.toml"
        conf.write_text(f'[smtp]\nhost = "127.0.0.1"\nport = {port}\nfrom = "spine@lab.example"\n')
        code = main(["batch", str(tmp_path / "cases"), "--out", str(tmp_path / "out"), "--no-progress",
                     "--mail-to", "team@clinic.example", "--mail-config", str(conf)])
    finally:
        ctl.stop()
    assert code == 1
    (_, rcpts, content, _, _), = inbox.messages
    m = _parse(content)
    assert rcpts == ["team@clinic.example"] and "1 with failures" in m["Subject"]
    assert "broken: unreadable" in m.get_body(("plain",)).get_content()
    assert [p.get_filename() for p in m.iter_attachments()] == ["summary.json"]
