//! AP binned by object distance or camera height.
