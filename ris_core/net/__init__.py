"""The protocol, sans-IO: wire messages and their codecs, authentication and replay, transactions
and the datagram endpoint core. No sockets, no clock, no asyncio (docs/protocol.md)."""
