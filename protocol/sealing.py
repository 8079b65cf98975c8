"""A session's key sealed to its opener: nobody on the way (a sniffer of a `tcp/` link, a `pds
relay`, a `pds router`) can read it (docs/security.md, "Keys in transit").

The opener makes an X25519 key pair for the one open and sends its public key (`seal_to` in the
open). The controller makes an X25519 key pair of its own for the one reply, and seals the key:

    shared   = X25519(controller's private, opener's public)
    aead_key = HKDF-SHA256(shared, salt = none, info = INFO ‖ controller's public ‖ opener's)
    sealed   = ChaCha20-Poly1305(aead_key, nonce = 12 zero bytes, the key, aad = context)

with `context` = b"pds session key\\0" ‖ robot ‖ b"\\0" ‖ session id, so a sealed key opens
only as the key of that session of that robot. Every seal has a fresh key pair, so every
AEAD key is used once, and a constant nonce is safe (as in HPKE's single-shot mode). The reply
carries the controller's public key and the ciphertext (with its 16-byte tag), base64url.

An opener whose private key never left its process is the only one that can open it; the
controller forgets its own at once. What this does not hide: that a session was opened, its
id, limits and label (the status shows those to everyone anyway).
"""

from __future__ import annotations

import base64
import binascii
import hmac

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305
from cryptography.hazmat.primitives.kdf.hkdf import HKDF
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

INFO = b"pds sealed session key v1"
PUBLIC_KEY_PATTERN = r"^[A-Za-z0-9_-]{43}$"
"""An X25519 public key, 32 bytes, base64url without padding."""
_NONCE = bytes(12)
_LOW_ORDER = frozenset(
    bytes.fromhex(point)
    for point in (
        "00" * 32,
        "01" + "00" * 31,
        "e0eb7a7c3b41b8ae1656e3faf19fc46ada098deb9c32b1fd866205165f49b800",
        "5f9c95bca3508c24b1d0b1559c83ef5b04445cc4581c8e86d8224eddd09f1157",
        "ec" + "ff" * 30 + "7f",  # p − 1
        "ed" + "ff" * 30 + "7f",  # p (0, not reduced)
        "ee" + "ff" * 30 + "7f",  # p + 1 (1, not reduced)
    )
)
"""The X25519 public keys of small order (their top bit cleared): an exchange with one gives
all zeros (libsodium refuses the same list)."""


class SealError(ValueError):
    """A sealed key that does not open: not for this opener, session or robot, or altered."""


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def _unb64(text: str, size: int | None = None) -> bytes:
    try:
        data = base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))
    except (binascii.Error, ValueError) as err:
        raise SealError(f"not base64url: {err}") from err
    if size is not None and len(data) != size:
        raise SealError(f"expected {size} bytes, got {len(data)}")
    return data


def _context(robot: str, session: str) -> bytes:
    return b"pds session key\0" + robot.encode() + b"\0" + session.encode()


def _aead(shared: bytes, sender_public: bytes, recipient_public: bytes) -> ChaCha20Poly1305:
    hkdf = HKDF(
        algorithm=hashes.SHA256(),
        length=32,
        salt=None,
        info=INFO + sender_public + recipient_public,
    )
    return ChaCha20Poly1305(hkdf.derive(shared))


def _raw(public: X25519PublicKey) -> bytes:
    return public.public_bytes(Encoding.Raw, PublicFormat.Raw)


def session_proof(key: str, action: str, robot: str, session: str) -> str:
    """What an owner sends instead of its session's key to close or inspect it: HMAC-SHA256
    with the key of the action, robot and session, base64url. It proves the key without
    showing it; played back it can only repeat that one action on that one session (closing
    a closed session, reading a status the robot's status shows anyway)."""
    message = b"pds session " + action.encode() + b"\0" + robot.encode() + b"\0" + session.encode()
    return _b64(hmac.digest(key.encode(), message, "sha256"))


def check_public_key(text: str) -> str:
    """`text` if it is a usable X25519 public key (32 bytes base64url, not of small order);
    ValueError saying why not (for pydantic)."""
    try:
        raw = bytearray(_unb64(text, 32))
    except SealError as err:
        raise ValueError(f"an X25519 public key: {err}") from None
    raw[31] &= 0x7F
    if bytes(raw) in _LOW_ORDER:
        raise ValueError("an X25519 public key of small order: no key can be sealed to it")
    return text


def seal_key(key: str, recipient: str, robot: str, session: str) -> tuple[str, str]:
    """`key` sealed to the `recipient`'s public key (base64url) for that session of that robot:
    (the sender's one-time public key, the ciphertext), both base64url. SealError if the
    recipient is not a public key."""
    recipient_raw = _unb64(recipient, 32)
    ephemeral = X25519PrivateKey.generate()
    sender_raw = _raw(ephemeral.public_key())
    try:
        shared = ephemeral.exchange(X25519PublicKey.from_public_bytes(recipient_raw))
    except ValueError as err:  # a low-order point: the exchange would be all zeros
        raise SealError(f"seal_to is not a usable X25519 public key ({err})") from err
    sealed = _aead(shared, sender_raw, recipient_raw).encrypt(
        _NONCE, key.encode(), _context(robot, session)
    )
    return _b64(sender_raw), _b64(sealed)


class KeyOpener:
    """The opener's side: a one-time key pair, whose public key goes in the open's `seal_to`,
    and the private key that opens the reply's sealed key."""

    def __init__(self) -> None:
        self._private = X25519PrivateKey.generate()
        self._public_raw = _raw(self._private.public_key())
        self.public_key = _b64(self._public_raw)
        """For `OpenSession.seal_to`."""

    def open(self, sender: str, sealed: str, robot: str, session: str) -> str:
        """The session key from the reply's `sender` public key and `sealed` ciphertext;
        SealError if it was not sealed to this opener for that session of that robot."""
        sender_raw = _unb64(sender, 32)
        try:
            shared = self._private.exchange(X25519PublicKey.from_public_bytes(sender_raw))
            plain = _aead(shared, sender_raw, self._public_raw).decrypt(
                _NONCE, _unb64(sealed), _context(robot, session)
            )
        except (InvalidTag, ValueError) as err:
            raise SealError(
                f"the session key does not open for session {session!r} of {robot!r}"
            ) from err
        return plain.decode()
