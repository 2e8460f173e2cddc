//! The tract operators built on our kernels ([`super::kernels`]) and the graph passes that swap
//! them in: the strided f32 matmul ([`matmul`]), fused attention ([`attention`]), the int8
//! activation ops ([`qops`]) and the int8 linear layer ([`int8linear`]). An op here unpacks
//! tract's tensors, checks shapes and calls a kernel with the ISA chosen at load; it holds no
//! SIMD of its own.

pub mod attention;
pub mod int8linear;
pub mod matmul;
pub mod qops;
