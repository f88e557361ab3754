//! wksp
