//! Physics benchmark (filled in below).
