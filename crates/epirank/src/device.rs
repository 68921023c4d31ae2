//! `--device cpu|cuda|auto` and `--threads N`, shared by every tensor command.

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};

/// Where tensors run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum DeviceArg {
    /// CUDA when available, else CPU.
    #[default]
    Auto,
    Cpu,
    Cuda,
}

/// Device and CPU-thread options.
#[derive(Debug, Clone, Args)]
pub struct DeviceOpts {
    /// Device to run on.
    #[arg(long, value_enum, default_value_t = DeviceArg::Auto)]
    pub device: DeviceArg,
    /// CPU threads for libtorch (default: libtorch's choice, all cores).
    #[arg(long)]
    pub threads: Option<i32>,
}

impl DeviceOpts {
    /// Applies the thread setting and resolves the device.
    pub fn resolve(&self) -> Result<tch::Device> {
        if let Some(n) = self.threads {
            if n < 1 {
                bail!("--threads must be at least 1, got {n}");
            }
            tch::set_num_threads(n);
        }
        Ok(match self.device {
            DeviceArg::Cpu => tch::Device::Cpu,
            DeviceArg::Cuda if tch::Cuda::is_available() => tch::Device::Cuda(0),
            DeviceArg::Cuda => {
                bail!("--device cuda: no CUDA device is available (use --device cpu or auto)")
            }
            DeviceArg::Auto => tch::Device::cuda_if_available(),
        })
    }
}
