"""Network and hub facts that both sides check: loopback addresses and the hub's offline flag."""

from __future__ import annotations

import ipaddress
import os
import socket


def is_loopback(host: str) -> bool:
    """True when every address `host` names is a loopback one (127.0.0.0/8, ::1): an IP literal
    is read as it is, a name ('localhost') is resolved. False for 0.0.0.0, a LAN address, or a
    name that does not resolve."""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except (socket.gaierror, UnicodeError):
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def hub_offline() -> bool:
    """True when `HF_HUB_OFFLINE` asks the Hugging Face libraries not to reach the hub (any
    value but unset, '', '0' or 'false')."""
    return os.environ.get("HF_HUB_OFFLINE", "0").strip().lower() not in ("0", "", "false")


__all__ = ["hub_offline", "is_loopback"]
