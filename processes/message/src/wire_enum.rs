//! [`wire_enum!`]: a `#[repr(u32)]` enum of a message field, with the conversion from the raw
//! `u32` a message carries and (optionally) each variant's name in logs and recordings.

/// Declares a `#[repr(u32)]` enum of a message field (deriving `Debug`, `Clone`, `Copy`,
/// `PartialEq`, `Eq`, `Hash`) and its `from_u32`, the variant of a raw value (None for a value
/// no variant has). Written `Variant = value => "name",` the variants also get `name`, their
/// names; the docs of `from_u32` and `name` are given after the enum.
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        pub enum $ty:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $value:literal => $label:literal, )+
        }
        $(#[$from_doc:meta])* fn from_u32;
        $(#[$name_doc:meta])* fn name;
    ) => {
        wire_enum! {
            $(#[$meta])*
            pub enum $ty {
                $( $(#[$vmeta])* $variant = $value, )+
            }
            $(#[$from_doc])* fn from_u32;
        }

        impl $ty {
            $(#[$name_doc])*
            pub fn name(self) -> &'static str {
                match self {
                    $( $ty::$variant => $label, )+
                }
            }
        }
    };
    (
        $(#[$meta:meta])*
        pub enum $ty:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $value:literal, )+
        }
        $(#[$from_doc:meta])* fn from_u32;
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $ty {
            $( $(#[$vmeta])* $variant = $value, )+
        }

        impl $ty {
            $(#[$from_doc])*
            pub fn from_u32(v: u32) -> Option<Self> {
                match v {
                    $( $value => Some($ty::$variant), )+
                    _ => None,
                }
            }
        }
    };
}

pub(crate) use wire_enum;
