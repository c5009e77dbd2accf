"""The wire protocol's parts: typed field codecs (:mod:`.fields`) and the message table
(:mod:`.messages`). :mod:`ris_core.net.protocol` adds the header and is what the daemons import."""
