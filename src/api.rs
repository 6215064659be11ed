//! proto <-> domain (in progress).
