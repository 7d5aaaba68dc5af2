//! The s2m2 wire contract (filled by the depth-service work).
