//! The BOP dataset layout writer.
