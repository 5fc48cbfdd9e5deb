"""The operator cookie of a classroom lab (issue 11): the token is traded once on ``/login``.

Plain logic, no server and no browser: a valid cookie makes an operator; a forged, an
expired, another lab's or another run's cookie, and a valid one sent by another site's
page, only watch; ``/login`` with a wrong or absent token sets no cookie, says what to
do, and goes through the back-off. (The HTTP route on a real viser server is checked in
``tests/test_faults_serve.py``; the whole exchange in a browser in
``tests/test_browser_access.py``.)
"""

from __future__ import annotations

from lunar_demo.app.access import Access, Backoff, Handshake, OperatorCookie, cookie_value

PORT = 8080
LAB = f"10.0.0.5:{PORT}"


def page(cookie: str | None, origin: str | None = f"http://{LAB}") -> Handshake:
    """What the lab's own page at http://10.0.0.5:8080/ sends when it opens its websocket."""
    return Handshake(path="/", host=LAB, origin=origin, remote="10.0.0.7", cookie=cookie)


class Clock:
    def __init__(self, t: float = 1_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def set_cookie(headers: list[tuple[str, str]]) -> str | None:
    return next((v for k, v in headers if k.lower() == "set-cookie"), None)


def test_a_valid_cookie_makes_an_operator_and_every_other_cookie_only_watches():
    clock = Clock()
    access = Access(True, "sesame", port=PORT, cookie=OperatorCookie(PORT, ttl_s=3600, clock=clock))
    name = access.cookie.name
    good = access.cookie.issue()
    assert access.admit(1, page(f"theme=dark; {name}={good}"))  # among the host's other cookies
    assert access.is_operator(1)

    expiry, sig = good.split(".")[1:]
    forged = {
        "altered signature": f"v1.{expiry}.{sig[:-1]}{'0' if sig[-1] != '0' else '1'}",
        "a later expiry, same signature": f"v1.{int(expiry) + 86400}.{sig}",
        "not a cookie of this format": "admin",
        "another run of this lab": OperatorCookie(PORT, ttl_s=3600, clock=clock).issue(),
    }
    for cid, (what, value) in enumerate(forged.items(), start=2):
        assert not access.admit(cid, page(f"{name}={value}")), what
        assert "cookie" in access.why_watching(cid), what

    # Another lab on this machine: cookies are per host, not per port, so the name differs.
    other_lab = Access(True, "sesame", port=PORT + 1)
    assert not access.admit(10, page(f"{other_lab.cookie.name}={other_lab.cookie.issue()}"))
    assert access.why_watching(10) == "no token"
    # The right cookie sent by another site's page (or another port's: same site, other origin).
    assert not access.admit(11, page(f"{name}={good}", origin="http://evil.example"))
    assert not access.admit(12, page(f"{name}={good}", origin=f"http://10.0.0.5:{PORT + 1}"))
    assert not access.admit(13, page(None))  # no cookie at all

    clock.t += 3601  # expired
    assert not access.admit(14, page(f"{name}={good}"))
    assert "expired" in access.why_watching(14)
    assert [access.is_operator(c) for c in range(1, 15)] == [True] + [False] * 13


def test_login_trades_only_the_right_token_for_a_cookie_and_backs_off():
    access = Access(True, "sesame-token", port=PORT, backoff=Backoff(free=1, base_s=60.0, max_s=60.0))
    assert access.http("/", {}, "10.0.0.7") is None  # viser serves the page
    assert access.http("/index.html?token=x", {}, "10.0.0.7") is None

    status, headers, body = access.http("/login", {}, "10.0.0.7")  # a link without its token
    assert status == 403 and set_cookie(headers) is None
    assert b"carries no operator token" in body and b"Operator token" in body

    status, headers, body = access.http("/login?token=%3Cscript%3Ealert(1)%3C/script%3E", {}, "10.0.0.7")
    assert status == 403 and set_cookie(headers) is None
    assert b"not the operator token" in body and b"<script>" not in body  # nothing echoed
    status, headers, body = access.http("/login?token=guess", {}, "10.0.0.7")  # short: still counts here
    assert status == 403 and set_cookie(headers) is None and b"Wait 60 s" in body
    # While it waits, even the right token is not checked (and sets no cookie).
    status, headers, body = access.http("/login?token=sesame-token", {}, "10.0.0.7")
    assert status == 429 and set_cookie(headers) is None and b"wait 60 s" in body

    # Another address with the right token: a redirect to the plain page and the cookie.
    status, headers, body = access.http("/login?token=sesame-token", {}, "10.0.0.8")
    assert status == 303 and dict(headers)["Location"] == "/"
    header = set_cookie(headers)
    attrs = [a.strip() for a in header.split(";")]
    assert {"HttpOnly", "SameSite=Strict", "Path=/"} <= set(attrs)
    value = cookie_value(header, access.cookie.name)
    assert access.admit(1, page(f"{access.cookie.name}={value}"))
    assert "sesame-token" not in header


def test_a_local_lab_has_no_sign_in():
    access = Access(False, port=PORT)
    status, headers, _ = access.http("/login?token=anything", {}, "127.0.0.1")
    assert status == 303 and set_cookie(headers) is None
    value = Access(True, port=PORT).cookie.issue()  # a cookie never replaces the local-address check
    assert not access.admit(1, Handshake(host=LAB, origin=f"http://{LAB}", cookie=f"{access.cookie.name}={value}"))
